//! Target `weight_chunks`: the assembler that puts a weights version back together
//! from its gRPC chunks.

use arbitrary::Arbitrary;
use bytes::Bytes;
use descrl_proto::v1::WeightChunk;
use descrl_transport::weights::{checksum, to_chunks, Assembler, Weights};

/// How a stream of weight chunks goes wrong.
#[derive(Debug, Arbitrary)]
pub enum ChunkEdit {
    Remove(u8),
    Duplicate(u8),
    Swap(u8, u8),
    TotalBytes(u8, u64),
    TotalChunks(u8, u32),
    Index(u8, u32),
    Version(u8, u64),
    Checksum(u8, u32),
    Flip(u8, u16),
    Bytes(u8, Vec<u8>),
    /// A chunk from nowhere.
    Insert(u8, u64, u32, u32, u64, Vec<u8>),
}

/// Two versions cut into chunks, then edited.
#[derive(Debug, Arbitrary)]
pub struct ChunkStream {
    pub first_len: u16,
    pub second_len: u16,
    pub chunk_bytes: u8,
    pub edits: Vec<ChunkEdit>,
}

fn blob(version: u64, len: u16) -> Weights {
    Weights {
        version,
        format: "safetensors".into(),
        bytes: Bytes::from(
            (0..len as usize)
                .map(|i| (i as u64 * 31 + version) as u8)
                .collect::<Vec<u8>>(),
        ),
    }
}

/// Weight chunks as they might come: whatever the assembler hands out is whole and
/// checked, it never holds more than its limit, and an unedited stream comes out as
/// it went in.
pub fn weight_chunks(input: ChunkStream) {
    const LIMIT: u64 = 1 << 20;
    let sent = [blob(7, input.first_len), blob(8, input.second_len)];
    let chunk_bytes = (input.chunk_bytes as usize).max(1) * 64;
    let mut chunks: Vec<WeightChunk> = sent
        .iter()
        .flat_map(|w| to_chunks(w, chunk_bytes))
        .collect();
    let edited = !input.edits.is_empty();
    for edit in input.edits {
        let n = chunks.len();
        if n == 0 {
            break;
        }
        let at = |i: u8| i as usize % n;
        match edit {
            ChunkEdit::Remove(i) => {
                chunks.remove(at(i));
            }
            ChunkEdit::Duplicate(i) => {
                let c = chunks[at(i)].clone();
                chunks.insert(at(i), c);
            }
            ChunkEdit::Swap(i, j) => chunks.swap(at(i), at(j)),
            ChunkEdit::TotalBytes(i, v) => chunks[at(i)].total_bytes = v,
            ChunkEdit::TotalChunks(i, v) => chunks[at(i)].total_chunks = v,
            ChunkEdit::Index(i, v) => chunks[at(i)].chunk_index = v,
            ChunkEdit::Version(i, v) => chunks[at(i)].version = v,
            ChunkEdit::Checksum(i, v) => chunks[at(i)].checksum = v,
            ChunkEdit::Flip(i, b) => {
                let c = &mut chunks[at(i)];
                if !c.bytes.is_empty() {
                    let mut v = c.bytes.to_vec();
                    let k = b as usize % v.len();
                    v[k] ^= 0x5a;
                    c.bytes = Bytes::from(v);
                }
            }
            ChunkEdit::Bytes(i, b) => chunks[at(i)].bytes = Bytes::from(b),
            ChunkEdit::Insert(i, version, index, total, total_bytes, b) => {
                let c = WeightChunk {
                    version,
                    chunk_index: index,
                    total_chunks: total,
                    total_bytes,
                    checksum: checksum(&b),
                    format: "safetensors".into(),
                    bytes: Bytes::from(b),
                };
                chunks.insert(at(i), c);
            }
        }
    }
    let mut assembler = Assembler::with_limit(LIMIT);
    let mut out = Vec::new();
    for c in chunks {
        match assembler.push(c) {
            Ok(Some(w)) => {
                assert!(
                    w.bytes.len() as u64 <= LIMIT,
                    "a blob over the limit came out"
                );
                out.push(w);
            }
            Ok(None) => {}
            Err(e) => assert!(!e.to_string().is_empty()),
        }
    }
    if !edited {
        assert_eq!(
            out,
            sent.to_vec(),
            "an unedited stream did not come out whole"
        );
    }
}
