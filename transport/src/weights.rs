//! Policy weights in transit: a version's blob, cut into [`WeightChunk`]s for gRPC
//! and put back together on the other side with every check a truncated or mixed-up
//! stream would fail (order, totals, length, CRC-32).
//!
//! What the blob holds (a safetensors file, a tch VarStore) is the model crate's
//! business; `format` names it.

use bytes::{Bytes, BytesMut};
use descrl_proto::v1::WeightChunk;

/// One version of the policy weights.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Weights {
    pub version: u64,
    /// Serialisation of `bytes`, e.g. "safetensors".
    pub format: String,
    pub bytes: Bytes,
}

/// Why chunks could not be put back together.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WeightError {
    #[error("weights version {version}: expected chunk {expected}, got chunk {got} of {total}")]
    Order {
        version: u64,
        expected: u32,
        got: u32,
        total: u32,
    },
    #[error("weights version {version}: chunk {index} says {field} = {got}, earlier chunks said {expected}")]
    Inconsistent {
        version: u64,
        index: u32,
        field: &'static str,
        expected: u64,
        got: u64,
    },
    #[error("weights version {version}: blob is {got} bytes, its header says {expected}")]
    Length {
        version: u64,
        expected: u64,
        got: u64,
    },
    #[error("weights version {version}: CRC-32 {got:#010x} does not match the header's {expected:#010x}")]
    Checksum {
        version: u64,
        expected: u32,
        got: u32,
    },
    #[error("weights version {version}: total_chunks is 0")]
    NoChunks { version: u64 },
    #[error("weights version {version}: total_bytes {total_bytes} is over this receiver's limit of {limit} bytes")]
    TooLarge {
        version: u64,
        total_bytes: u64,
        limit: u64,
    },
    #[error("weights version {version}: chunk {index} brings the blob to {got} bytes, past its header's total of {expected}")]
    Overrun {
        version: u64,
        index: u32,
        expected: u64,
        got: u64,
    },
}

/// The largest blob an [`Assembler`] takes unless told otherwise (1 GiB; the shipped
/// networks are a few MB, the paper-size one tens of MB).
pub const MAX_WEIGHT_BYTES: u64 = 1 << 30;

/// What an [`Assembler`] reserves when a version starts, at most: the header's
/// `total_bytes` is the sender's claim, not a reason to allocate; past this the buffer
/// grows as the bytes arrive.
const RESERVE_BYTES: u64 = 16 << 20;

/// CRC-32 (IEEE) of a blob.
pub fn checksum(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

/// Cuts a version into chunks of at most `chunk_bytes` (≥ 1); an empty blob is one
/// empty chunk. Chunks share the blob's memory.
pub fn to_chunks(w: &Weights, chunk_bytes: usize) -> Vec<WeightChunk> {
    let chunk_bytes = chunk_bytes.max(1);
    let total = w.bytes.len().div_ceil(chunk_bytes).max(1);
    let crc = checksum(&w.bytes);
    (0..total)
        .map(|i| {
            let start = i * chunk_bytes;
            let end = (start + chunk_bytes).min(w.bytes.len());
            WeightChunk {
                version: w.version,
                chunk_index: i as u32,
                total_chunks: total as u32,
                total_bytes: w.bytes.len() as u64,
                bytes: w.bytes.slice(start..end),
                checksum: crc,
                format: w.format.clone(),
            }
        })
        .collect()
}

/// Puts chunks back together, one version at a time. A chunk 0 starts a new version
/// (dropping any half-received one: the sender moved on).
#[derive(Debug)]
pub struct Assembler {
    current: Option<(WeightChunk, BytesMut)>,
    next_index: u32,
    limit: u64,
}

impl Default for Assembler {
    fn default() -> Self {
        Self::with_limit(MAX_WEIGHT_BYTES)
    }
}

impl Assembler {
    pub fn new() -> Self {
        Self::default()
    }

    /// An assembler that refuses versions of more than `limit` bytes.
    pub fn with_limit(limit: u64) -> Self {
        Assembler {
            current: None,
            next_index: 0,
            limit,
        }
    }

    /// Feeds one chunk; returns the whole version after its last chunk.
    pub fn push(&mut self, chunk: WeightChunk) -> Result<Option<Weights>, WeightError> {
        if chunk.total_chunks == 0 {
            return Err(WeightError::NoChunks {
                version: chunk.version,
            });
        }
        if chunk.chunk_index == 0 {
            self.current = None;
            if chunk.total_bytes > self.limit {
                return Err(WeightError::TooLarge {
                    version: chunk.version,
                    total_bytes: chunk.total_bytes,
                    limit: self.limit,
                });
            }
            let mut buf = BytesMut::with_capacity(chunk.total_bytes.min(RESERVE_BYTES) as usize);
            Self::append(&mut buf, &chunk, chunk.total_bytes)?;
            let head = WeightChunk {
                bytes: Bytes::new(),
                ..chunk
            };
            self.current = Some((head, buf));
            self.next_index = 1;
        } else {
            let Some((head, buf)) = self.current.as_mut() else {
                return Err(WeightError::Order {
                    version: chunk.version,
                    expected: 0,
                    got: chunk.chunk_index,
                    total: chunk.total_chunks,
                });
            };
            if chunk.chunk_index != self.next_index {
                let e = WeightError::Order {
                    version: chunk.version,
                    expected: self.next_index,
                    got: chunk.chunk_index,
                    total: chunk.total_chunks,
                };
                self.current = None;
                return Err(e);
            }
            for (field, expected, got) in [
                ("version", head.version, chunk.version),
                (
                    "total_chunks",
                    u64::from(head.total_chunks),
                    u64::from(chunk.total_chunks),
                ),
                ("total_bytes", head.total_bytes, chunk.total_bytes),
                (
                    "checksum",
                    u64::from(head.checksum),
                    u64::from(chunk.checksum),
                ),
            ] {
                if expected != got {
                    let e = WeightError::Inconsistent {
                        version: head.version,
                        index: chunk.chunk_index,
                        field,
                        expected,
                        got,
                    };
                    self.current = None;
                    return Err(e);
                }
            }
            if let Err(e) = Self::append(buf, &chunk, head.total_bytes) {
                self.current = None;
                return Err(e);
            }
            self.next_index += 1;
        }
        let done = self
            .current
            .as_ref()
            .is_some_and(|(h, _)| self.next_index == h.total_chunks);
        if !done {
            return Ok(None);
        }
        let Some((head, buf)) = self.current.take() else {
            return Ok(None);
        };
        let bytes = buf.freeze();
        if bytes.len() as u64 != head.total_bytes {
            return Err(WeightError::Length {
                version: head.version,
                expected: head.total_bytes,
                got: bytes.len() as u64,
            });
        }
        let crc = checksum(&bytes);
        if crc != head.checksum {
            return Err(WeightError::Checksum {
                version: head.version,
                expected: head.checksum,
                got: crc,
            });
        }
        Ok(Some(Weights {
            version: head.version,
            format: head.format,
            bytes,
        }))
    }

    /// Adds `chunk`'s bytes to `buf`, unless they would take it past `total` bytes.
    fn append(buf: &mut BytesMut, chunk: &WeightChunk, total: u64) -> Result<(), WeightError> {
        let got = buf.len() as u64 + chunk.bytes.len() as u64;
        if got > total {
            return Err(WeightError::Overrun {
                version: chunk.version,
                index: chunk.chunk_index,
                expected: total,
                got,
            });
        }
        buf.extend_from_slice(&chunk.bytes);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn w(len: usize) -> Weights {
        Weights {
            version: 3,
            format: "raw".into(),
            bytes: Bytes::from((0..len).map(|i| (i * 7) as u8).collect::<Vec<u8>>()),
        }
    }

    #[test]
    fn chunks_round_trip() {
        for len in [0, 1, 10, 11, 100] {
            let weights = w(len);
            let chunks = to_chunks(&weights, 10);
            assert_eq!(chunks.len(), len.div_ceil(10).max(1));
            let mut a = Assembler::new();
            let mut out = None;
            for c in chunks {
                assert!(out.is_none());
                out = a.push(c).unwrap();
            }
            assert_eq!(out.unwrap(), weights);
        }
    }

    #[test]
    fn missing_chunk_is_an_order_error() {
        let mut chunks = to_chunks(&w(30), 10);
        chunks.remove(1);
        let mut a = Assembler::new();
        assert!(a.push(chunks[0].clone()).unwrap().is_none());
        let e = a.push(chunks[1].clone()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "weights version 3: expected chunk 1, got chunk 2 of 3"
        );
    }

    #[test]
    fn corrupt_bytes_fail_the_checksum() {
        let mut chunks = to_chunks(&w(30), 10);
        let mut raw = chunks[2].bytes.to_vec();
        raw[0] ^= 1;
        chunks[2].bytes = Bytes::from(raw);
        let mut a = Assembler::new();
        a.push(chunks[0].clone()).unwrap();
        a.push(chunks[1].clone()).unwrap();
        assert!(matches!(
            a.push(chunks[2].clone()),
            Err(WeightError::Checksum { .. })
        ));
    }

    #[test]
    fn a_claimed_size_over_the_limit_is_refused_without_allocating_it() {
        let mut chunks = to_chunks(&w(30), 10);
        chunks[0].total_bytes = u64::MAX;
        let mut a = Assembler::new();
        let e = a.push(chunks[0].clone()).unwrap_err();
        assert!(matches!(e, WeightError::TooLarge { .. }), "{e}");
        let mut small = Assembler::with_limit(20);
        let e = small.push(to_chunks(&w(30), 10)[0].clone()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "weights version 3: total_bytes 30 is over this receiver's limit of 20 bytes"
        );
    }

    #[test]
    fn bytes_past_the_declared_total_are_refused_when_they_come() {
        // A header that claims 30 bytes in 1,000 chunks: before, every chunk was
        // kept until the 1,000th, however many bytes they brought.
        let mut chunks = to_chunks(&w(30), 10);
        for c in &mut chunks {
            c.total_chunks = 1000;
        }
        let mut a = Assembler::new();
        for c in &chunks {
            assert!(a.push(c.clone()).unwrap().is_none());
        }
        let mut extra = chunks[2].clone();
        extra.chunk_index = 3;
        let e = a.push(extra).unwrap_err();
        assert_eq!(
            e.to_string(),
            "weights version 3: chunk 3 brings the blob to 40 bytes, past its header's total of 30"
        );
        // The next version starts clean.
        let mut b = Assembler::new();
        let weights = w(25);
        let mut out = None;
        for c in to_chunks(&weights, 10) {
            out = b.push(c).unwrap();
        }
        assert_eq!(out.unwrap(), weights);
    }

    #[test]
    fn truncated_chunk_fails_the_length() {
        let mut chunks = to_chunks(&w(30), 10);
        chunks[2].bytes = chunks[2].bytes.slice(..5);
        let mut a = Assembler::new();
        a.push(chunks[0].clone()).unwrap();
        a.push(chunks[1].clone()).unwrap();
        let e = a.push(chunks[2].clone()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "weights version 3: blob is 25 bytes, its header says 30"
        );
    }
}
