//! Target `tensor`: a wire tensor read every way the services read one.

use descrl_proto::v1::Tensor as PbTensor;
use descrl_transport::{tensor, validate};
use prost::Message;

/// Bytes of a `Tensor` message, read every way the services read one.
pub fn tensor(data: &[u8]) {
    let Ok(t) = PbTensor::decode(data) else {
        return;
    };
    let _ = tensor::numel(&t.shape);
    let sized = tensor::check_byte_length(&t, "t");
    let reads = [
        tensor::to_u8(&t, "t").map(|v| v.len()),
        tensor::to_f32(&t, "t").map(|v| v.len() * 4),
        tensor::to_i64(&t, "t").map(|v| v.len() * 8),
    ];
    if sized.is_err() {
        assert!(
            reads.iter().all(Result::is_err),
            "a tensor whose bytes do not match its shape was read"
        );
    }
    for len in reads.into_iter().flatten() {
        assert_eq!(len, t.bytes.len(), "a typed read changed the byte count");
    }
    let _ = validate::first_non_finite(&t.bytes);
}
