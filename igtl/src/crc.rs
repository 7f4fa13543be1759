//! CRC-64 as OpenIGTLink computes it over a message's body: ECMA-182
//! (polynomial 0x42F0E1EBA9EA3693), most significant bit first, initial
//! value 0, no final xor. The check value of "123456789" is
//! 0x6C40DF5F0B497347, as catalogued for CRC-64/ECMA-182.

const POLYNOMIAL: u64 = 0x42F0_E1EB_A9EA_3693;

/// One byte's worth of the shift register, made once at compile time.
const TABLE: [u64; 256] = {
    let mut table = [0u64; 256];
    let mut byte = 0;
    while byte < 256 {
        let mut crc = (byte as u64) << 56;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & (1 << 63) != 0 { (crc << 1) ^ POLYNOMIAL } else { crc << 1 };
            bit += 1;
        }
        table[byte] = crc;
        byte += 1;
    }
    table
};

/// The CRC of `bytes`.
pub fn crc64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0u64, |crc, &b| TABLE[((crc >> 56) as u8 ^ b) as usize] ^ (crc << 8))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bit by bit, straight from the definition: the table must agree.
    fn crc64_bitwise(bytes: &[u8]) -> u64 {
        let mut crc = 0u64;
        for &b in bytes {
            crc ^= (b as u64) << 56;
            for _ in 0..8 {
                crc = if crc & (1 << 63) != 0 { (crc << 1) ^ POLYNOMIAL } else { crc << 1 };
            }
        }
        crc
    }

    #[test]
    fn the_check_value_is_the_catalogued_one() {
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc64(b""), 0);
    }

    #[test]
    fn the_table_agrees_with_the_bitwise_definition() {
        let mut state = 0x1234_5678u32;
        let bytes: Vec<u8> = (0..4099)
            .map(|_| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (state >> 24) as u8
            })
            .collect();
        for len in [1, 7, 58, 4099] {
            assert_eq!(crc64(&bytes[..len]), crc64_bitwise(&bytes[..len]), "{len} bytes");
        }
    }
}
