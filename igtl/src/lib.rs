//! OpenIGTLink, the message format 3D Slicer's OpenIGTLinkIF, PLUS and
//! most image-guided-therapy tools use for live images and poses.
//!
//! Messages out ([`message`]) have header version 1, which every receiver
//! reads; messages in ([`read_message`]) may have header version 1 or 2
//! (version 2, the protocol's version 3, carries an extended header and
//! metadata around the content). A message in is refused before anything is
//! allocated when its body is larger than the reader allows, and after it is
//! read when its CRC-64 is wrong. No sockets here: the reader takes any
//! `Read`, the writer returns bytes.

mod crc;
mod header;
mod messages;

pub use crc::crc64;
pub use header::{DEVICE_NAME_BYTES, EXTENDED_HEADER_BYTES, HEADER_BYTES, Header, TYPE_BYTES, Timestamp, content_of_v2_body};
pub use messages::{
    Coordinates, IMAGE_HEADER_BYTES, ImageGeometry, Pose, STATUS_HEADER_BYTES, Status, TRANSFORM_BYTES, image_content, read_image, read_status, read_transform,
    status_code, status_content, transform_content,
};

use std::io::Read;

/// The port OpenIGTLink servers listen on unless told otherwise.
pub const DEFAULT_PORT: u16 = 18944;

#[derive(Debug, thiserror::Error)]
pub enum IgtlError {
    #[error("{0}")]
    Name(String),
    #[error("malformed message: {0}")]
    Malformed(String),
    #[error("not supported: {0}")]
    Unsupported(String),
    #[error("a {type_name} message of {body_bytes} bytes is larger than the {limit} bytes this reader takes")]
    TooLarge { type_name: String, body_bytes: u64, limit: u64 },
    #[error("header version {0} (versions 1 and 2 are read)")]
    Version(u16),
    #[error("the {type_name} message's CRC-64 is {found:#018x}, its body's is {computed:#018x}")]
    Crc { type_name: String, found: u64, computed: u64 },
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// One whole message: the 58-byte header (version 1) and the content.
pub fn message(type_name: &str, device_name: &str, timestamp: Timestamp, content: &[u8]) -> Result<Vec<u8>, IgtlError> {
    let header = Header {
        version: 1,
        type_name: type_name.to_owned(),
        device_name: device_name.to_owned(),
        timestamp,
        body_bytes: content.len() as u64,
        crc: crc64(content),
    };
    let mut out = Vec::with_capacity(HEADER_BYTES + content.len());
    out.extend_from_slice(&header.encode()?);
    out.extend_from_slice(content);
    Ok(out)
}

/// A message read: its header and its content (for header version 2,
/// without the extended header and the metadata).
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub header: Header,
    pub content: Vec<u8>,
}

/// Reads one message from `input`. `max_body_bytes` bounds what a sender
/// can make this side allocate.
pub fn read_message(input: &mut impl Read, max_body_bytes: u64) -> Result<Received, IgtlError> {
    let mut head = [0u8; HEADER_BYTES];
    input.read_exact(&mut head)?;
    let header = Header::decode(&head);
    if header.version != 1 && header.version != 2 {
        return Err(IgtlError::Version(header.version));
    }
    if header.body_bytes > max_body_bytes {
        return Err(IgtlError::TooLarge { type_name: header.type_name, body_bytes: header.body_bytes, limit: max_body_bytes });
    }
    let mut body = vec![0u8; header.body_bytes as usize];
    input.read_exact(&mut body)?;
    let computed = crc64(&body);
    if computed != header.crc {
        return Err(IgtlError::Crc { type_name: header.type_name, found: header.crc, computed });
    }
    let content = if header.version == 2 { content_of_v2_body(&body)?.to_vec() } else { body };
    Ok(Received { header, content })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v2_message(type_name: &str, content: &[u8], metadata: &[u8]) -> Vec<u8> {
        let mut body = vec![];
        body.extend_from_slice(&(EXTENDED_HEADER_BYTES as u16).to_be_bytes());
        body.extend_from_slice(&2u16.to_be_bytes());
        body.extend_from_slice(&(metadata.len() as u32 - 2).to_be_bytes());
        body.extend_from_slice(&9u32.to_be_bytes());
        body.extend_from_slice(content);
        body.extend_from_slice(metadata);
        let header = Header {
            version: 2,
            type_name: type_name.into(),
            device_name: "Slicer".into(),
            timestamp: Timestamp::default(),
            body_bytes: body.len() as u64,
            crc: crc64(&body),
        };
        [&header.encode().unwrap()[..], &body].concat()
    }

    #[test]
    fn a_message_reads_back_as_sent() {
        let status = status_content(&Status { code: status_code::OK, subcode: 0, error_name: "OK".into(), message: "tracking".into() }).unwrap();
        let bytes = message("STATUS", "Arm", Timestamp::from_unix_ns(5_000_000_000), &status).unwrap();
        let got = read_message(&mut &bytes[..], 1 << 20).unwrap();
        assert_eq!(got.header.type_name, "STATUS");
        assert_eq!(got.header.device_name, "Arm");
        assert_eq!(got.header.timestamp.seconds, 5);
        assert_eq!(got.content, status);
    }

    #[test]
    fn a_version_2_message_gives_its_content_without_the_metadata() {
        let bytes = v2_message("GET_STATUS", b"", &[0, 0, 1, 2, 3]);
        let got = read_message(&mut &bytes[..], 1 << 20).unwrap();
        assert_eq!(got.header.version, 2);
        assert_eq!(got.header.type_name, "GET_STATUS");
        assert!(got.content.is_empty());
        let bytes = v2_message("STRING", b"hello", &[0, 0]);
        assert_eq!(read_message(&mut &bytes[..], 1 << 20).unwrap().content, b"hello");
    }

    #[test]
    fn two_messages_on_one_stream_are_read_one_after_the_other() {
        let a = message("TRANSFORM", "Probe", Timestamp::default(), &transform_content(&Pose::translation([1.0, 2.0, 3.0]))).unwrap();
        let b = v2_message("STRING", b"next", &[0, 0]);
        let stream = [a, b].concat();
        let mut input = &stream[..];
        assert_eq!(read_transform(&read_message(&mut input, 1024).unwrap().content).unwrap().translation_mm, [1.0, 2.0, 3.0]);
        assert_eq!(read_message(&mut input, 1024).unwrap().content, b"next");
        assert!(matches!(read_message(&mut input, 1024), Err(IgtlError::Io(_))), "the end of the stream");
    }

    #[test]
    fn a_body_larger_than_the_limit_is_refused_before_it_is_read() {
        let mut bytes = message("IMAGE", "Volume", Timestamp::default(), &[0; 100]).unwrap();
        // A header that claims an exabyte: refused without allocating it.
        bytes[42..50].copy_from_slice(&u64::MAX.to_be_bytes());
        assert!(matches!(read_message(&mut &bytes[..], 1 << 20), Err(IgtlError::TooLarge { .. })));
    }

    #[test]
    fn a_corrupted_body_fails_its_crc() {
        let mut bytes = message("STATUS", "Arm", Timestamp::default(), b"0123456789012345678901234567890").unwrap();
        bytes[HEADER_BYTES + 3] ^= 0x10;
        assert!(matches!(read_message(&mut &bytes[..], 1 << 20), Err(IgtlError::Crc { .. })));
    }

    #[test]
    fn an_unknown_header_version_is_refused() {
        let mut bytes = message("STATUS", "Arm", Timestamp::default(), b"").unwrap();
        bytes[1] = 7;
        assert!(matches!(read_message(&mut &bytes[..], 1 << 20), Err(IgtlError::Version(7))));
    }
}
