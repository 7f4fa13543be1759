//! The 58-byte header every message starts with, and the extended header
//! that header version 2 puts at the start of the body.
//!
//! ```text
//! bytes  0..2    V            u16  header version (1; 2 adds the extended header)
//!        2..14   TYPE         char[12], zero-padded ("IMAGE", "TRANSFORM")
//!       14..34   DEVICE_NAME  char[20], zero-padded
//!       34..42   TIME_STAMP   u64  seconds in the upper 32 bits, the fraction
//!                                  of a second (in 2^-32 s) in the lower
//!       42..50   BODY_SIZE    u64  bytes after the header
//!       50..58   CRC64        u64  of the body (crate::crc64)
//! ```
//! All big-endian. With header version 2 the body is the extended header
//! (`EXT_HEADER_SIZE` u16, `METADATA_HEADER_SIZE` u16, `METADATA_SIZE` u32,
//! `MSG_ID` u32: 12 bytes), the content, then the metadata header and the
//! metadata; the content is what lies between.

use crate::IgtlError;

pub const HEADER_BYTES: usize = 58;
pub const TYPE_BYTES: usize = 12;
pub const DEVICE_NAME_BYTES: usize = 20;
/// The extended header's size as version 2 writes it; a reader takes the
/// size the message states, which may be larger.
pub const EXTENDED_HEADER_BYTES: usize = 12;

/// Seconds and a 32-bit binary fraction of a second, on the sender's clock
/// (here the Unix epoch, as the OpenIGTLink library uses it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Timestamp {
    pub seconds: u32,
    pub fraction: u32,
}

impl Timestamp {
    pub fn from_unix_ns(ns: u64) -> Timestamp {
        let seconds = (ns / 1_000_000_000) as u32;
        let nanos = ns % 1_000_000_000;
        Timestamp { seconds, fraction: ((nanos << 32) / 1_000_000_000) as u32 }
    }

    pub fn to_unix_ns(self) -> u64 {
        self.seconds as u64 * 1_000_000_000 + ((self.fraction as u64 * 1_000_000_000) >> 32)
    }

    fn to_wire(self) -> u64 {
        ((self.seconds as u64) << 32) | self.fraction as u64
    }

    fn from_wire(v: u64) -> Timestamp {
        Timestamp { seconds: (v >> 32) as u32, fraction: v as u32 }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub version: u16,
    pub type_name: String,
    pub device_name: String,
    pub timestamp: Timestamp,
    pub body_bytes: u64,
    pub crc: u64,
}

impl Header {
    pub fn encode(&self) -> Result<[u8; HEADER_BYTES], IgtlError> {
        let mut out = [0u8; HEADER_BYTES];
        out[0..2].copy_from_slice(&self.version.to_be_bytes());
        put_name(&mut out[2..14], &self.type_name, "type")?;
        put_name(&mut out[14..34], &self.device_name, "device name")?;
        out[34..42].copy_from_slice(&self.timestamp.to_wire().to_be_bytes());
        out[42..50].copy_from_slice(&self.body_bytes.to_be_bytes());
        out[50..58].copy_from_slice(&self.crc.to_be_bytes());
        Ok(out)
    }

    pub fn decode(bytes: &[u8; HEADER_BYTES]) -> Header {
        Header {
            version: u16::from_be_bytes([bytes[0], bytes[1]]),
            type_name: get_name(&bytes[2..14]),
            device_name: get_name(&bytes[14..34]),
            timestamp: Timestamp::from_wire(be_u64(&bytes[34..42])),
            body_bytes: be_u64(&bytes[42..50]),
            crc: be_u64(&bytes[50..58]),
        }
    }
}

/// The part of a version-2 body that is the message's content.
pub fn content_of_v2_body(body: &[u8]) -> Result<&[u8], IgtlError> {
    if body.len() < EXTENDED_HEADER_BYTES {
        return Err(IgtlError::Malformed(format!("a version-2 body of {} bytes has no room for its 12-byte extended header", body.len())));
    }
    let ext = u16::from_be_bytes([body[0], body[1]]) as usize;
    let meta_header = u16::from_be_bytes([body[2], body[3]]) as usize;
    let meta = u32::from_be_bytes([body[4], body[5], body[6], body[7]]) as usize;
    if ext < EXTENDED_HEADER_BYTES || ext + meta_header + meta > body.len() {
        return Err(IgtlError::Malformed(format!(
            "extended header {ext} + metadata header {meta_header} + metadata {meta} bytes do not fit a body of {}",
            body.len()
        )));
    }
    Ok(&body[ext..body.len() - meta_header - meta])
}

fn put_name(field: &mut [u8], name: &str, what: &str) -> Result<(), IgtlError> {
    if !name.is_ascii() || name.len() > field.len() || name.contains('\0') {
        return Err(IgtlError::Name(format!("the {what} {name:?} must be at most {} ASCII characters", field.len())));
    }
    field[..name.len()].copy_from_slice(name.as_bytes());
    Ok(())
}

fn get_name(field: &[u8]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(field.len());
    String::from_utf8_lossy(&field[..end]).into_owned()
}

pub(crate) fn be_u64(b: &[u8]) -> u64 {
    u64::from_be_bytes(b[..8].try_into().expect("8 bytes"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_header_reads_back_as_written_at_the_documented_offsets() {
        let h = Header {
            version: 1,
            type_name: "TRANSFORM".into(),
            device_name: "Probe".into(),
            timestamp: Timestamp { seconds: 0x0102_0304, fraction: 0x8000_0000 },
            body_bytes: 48,
            crc: 0xDEAD_BEEF_0BAD_F00D,
        };
        let bytes = h.encode().unwrap();
        assert_eq!(&bytes[0..2], &[0, 1]);
        assert_eq!(&bytes[2..11], b"TRANSFORM");
        assert!(bytes[11..14].iter().all(|&b| b == 0), "names are zero-padded");
        assert_eq!(&bytes[34..38], &[1, 2, 3, 4], "seconds in the upper half");
        assert_eq!(&bytes[38..42], &[0x80, 0, 0, 0]);
        assert_eq!(bytes[49], 48);
        assert_eq!(Header::decode(&bytes), h);
    }

    #[test]
    fn a_name_too_long_for_its_field_is_refused() {
        let h = Header { version: 1, type_name: "IMAGE".into(), device_name: "a".repeat(21), timestamp: Timestamp::default(), body_bytes: 0, crc: 0 };
        assert!(matches!(h.encode(), Err(IgtlError::Name(_))));
        let exactly = Header { device_name: "a".repeat(20), ..h };
        assert_eq!(Header::decode(&exactly.encode().unwrap()).device_name, "a".repeat(20), "a full field has no terminator");
    }

    #[test]
    fn a_timestamp_keeps_its_nanoseconds_to_the_fractions_resolution() {
        for ns in [0u64, 1, 999_999_999, 1_766_400_000_123_456_789] {
            let back = Timestamp::from_unix_ns(ns).to_unix_ns();
            assert!(ns - back <= 1, "{ns} ns came back as {back}");
        }
        assert_eq!(Timestamp::from_unix_ns(1_500_000_000), Timestamp { seconds: 1, fraction: 0x8000_0000 });
    }

    #[test]
    fn a_version_2_body_gives_the_content_between_its_headers() {
        let mut body = vec![];
        body.extend_from_slice(&12u16.to_be_bytes());
        body.extend_from_slice(&10u16.to_be_bytes()); // metadata header
        body.extend_from_slice(&5u32.to_be_bytes()); // metadata
        body.extend_from_slice(&7u32.to_be_bytes()); // message id
        body.extend_from_slice(b"content");
        body.extend_from_slice(&[0; 15]);
        assert_eq!(content_of_v2_body(&body).unwrap(), b"content");
        let lying = [&20u16.to_be_bytes()[..], &[0; 30]].concat();
        body.truncate(20);
        assert!(content_of_v2_body(&body).is_err(), "metadata past the end");
        assert!(content_of_v2_body(&[0; 8]).is_err());
        assert_eq!(content_of_v2_body(&lying).unwrap().len(), 12, "a larger extended header is skipped whole");
    }
}
