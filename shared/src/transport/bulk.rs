//! Bulk arrays on the wire: a 16-byte-aligned header, then the raw little-endian elements.
//!
//! ```text
//! magic "HDMA" | version u8 | dtype u8 | ndim u8 | reserved u8 | shape: ndim × u64 LE | data
//! ```
//! The same bytes travel over iceoryx2 (written straight into a loaned shared-memory slice) and
//! over zenoh.

use super::{Result, TransportError};

const MAGIC: &[u8; 4] = b"HDMA";
const VERSION: u8 = 1;

/// Element types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Dtype {
    /// Raw bytes (files such as checkpoints).
    U8 = 0,
    /// 32-bit floats.
    F32 = 1,
    /// 64-bit integers.
    I64 = 2,
}

impl Dtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::F32 => 4,
            Self::I64 => 8,
        }
    }

    fn from_code(code: u8) -> Option<Self> {
        [Self::U8, Self::F32, Self::I64].into_iter().find(|d| *d as u8 == code)
    }
}

/// A decoded header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    /// The element type.
    pub dtype: Dtype,
    /// The array's shape.
    pub shape: Vec<u64>,
}

impl Header {
    /// Bytes the header takes.
    pub fn len(&self) -> usize {
        8 + 8 * self.shape.len()
    }

    /// Always false: a header has at least its fixed part.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Bytes of the data that follows.
    pub fn data_len(&self) -> usize {
        self.shape.iter().product::<u64>() as usize * self.dtype.size()
    }

    /// Writes the header into the front of `out` (at least [`Header::len`] bytes).
    pub fn write(&self, out: &mut [u8]) {
        out[..4].copy_from_slice(MAGIC);
        out[4] = VERSION;
        out[5] = self.dtype as u8;
        out[6] = self.shape.len() as u8;
        out[7] = 0;
        for (i, d) in self.shape.iter().enumerate() {
            out[8 + 8 * i..16 + 8 * i].copy_from_slice(&d.to_le_bytes());
        }
    }

    /// Reads a header and checks that `bytes` holds exactly its data after it.
    pub fn read(bytes: &[u8]) -> Result<(Self, &[u8])> {
        let bad = |reason: String| TransportError::Decode { topic: "bulk array".into(), reason };
        if bytes.len() < 8 || &bytes[..4] != MAGIC {
            return Err(bad("no HDMA header".into()));
        }
        if bytes[4] != VERSION {
            return Err(bad(format!("header version {} (this build reads {VERSION})", bytes[4])));
        }
        let dtype =
            Dtype::from_code(bytes[5]).ok_or_else(|| bad(format!("dtype code {}", bytes[5])))?;
        let ndim = bytes[6] as usize;
        if bytes.len() < 8 + 8 * ndim {
            return Err(bad(format!("truncated header ({ndim} dimensions)")));
        }
        let shape = (0..ndim)
            .map(|i| {
                let mut b = [0u8; 8];
                b.copy_from_slice(&bytes[8 + 8 * i..16 + 8 * i]);
                u64::from_le_bytes(b)
            })
            .collect();
        let header = Self { dtype, shape };
        let data = &bytes[header.len()..];
        if data.len() != header.data_len() {
            return Err(bad(format!(
                "shape {:?} of {:?} needs {} data bytes, got {}",
                header.shape,
                dtype,
                header.data_len(),
                data.len()
            )));
        }
        Ok((header, data))
    }
}

/// Encodes f32 values of `shape`.
pub fn encode_f32(shape: &[u64], values: &[f32]) -> Vec<u8> {
    let header = Header { dtype: Dtype::F32, shape: shape.to_vec() };
    let mut out = vec![0u8; header.len() + 4 * values.len()];
    header.write(&mut out);
    for (chunk, v) in out[header.len()..].chunks_exact_mut(4).zip(values) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
    out
}

/// Decodes f32 values, checking the dtype.
pub fn decode_f32(bytes: &[u8]) -> Result<(Vec<u64>, Vec<f32>)> {
    let (header, data) = Header::read(bytes)?;
    if header.dtype != Dtype::F32 {
        return Err(TransportError::Decode {
            topic: "bulk array".into(),
            reason: format!("expected F32, got {:?}", header.dtype),
        });
    }
    let values =
        data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok((header.shape, values))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_and_bad_buffers_are_named() {
        let values: Vec<f32> = (0..6).map(|i| i as f32 * 0.5 - 1.0).collect();
        let bytes = encode_f32(&[2, 3], &values);
        assert_eq!(bytes.len(), 8 + 16 + 24);
        assert_eq!(&bytes[24..28], &(-1.0f32).to_le_bytes());
        assert_eq!(decode_f32(&bytes).unwrap(), (vec![2, 3], values));
        let e = decode_f32(&bytes[..bytes.len() - 1]).unwrap_err().to_string();
        assert!(e.contains("needs 24 data bytes, got 23"), "{e}");
        let e = decode_f32(b"nope").unwrap_err().to_string();
        assert!(e.contains("no HDMA header"), "{e}");
        let mut v2 = bytes.clone();
        v2[4] = 9;
        assert!(decode_f32(&v2).unwrap_err().to_string().contains("version 9"));
        let raw = Header { dtype: Dtype::U8, shape: vec![3] };
        let mut b = vec![0u8; raw.len() + 3];
        raw.write(&mut b);
        assert!(decode_f32(&b).unwrap_err().to_string().contains("expected F32"));
    }
}
