//! The DescRL wire protocol, package `descrl.v1` (docs/ARCHITECTURE.md §5).
//!
//! The `.proto` files under `proto/descrl/v1/` are the source of truth and document
//! every field; this crate is the Rust code `prost` and `tonic` generate from them at
//! build time (with `protox`, so no system `protoc` is needed), plus the
//! [`PROTOCOL_VERSION`] both sides of a connection must agree on.
//!
//! Besides the types: [`tensor`], the codec between observation buffers and
//! [`v1::Tensor`]s, and [`spec`], what a run's segments must contain. Checking
//! received messages against a spec and moving messages over gRPC or shared memory
//! live in `descrl-transport`. Without the default `grpc` feature the crate has no
//! tonic services, so a crate that only encodes and decodes (`descrl-rl`) does not
//! pull in a network stack.

/// Version of the messages and services below. Bump it on any change that an older
/// peer would misread; the learner refuses actors whose version differs.
pub const PROTOCOL_VERSION: u32 = 1;

/// Package `descrl.v1`: messages, `Learner`, `Teacher` and `Simulator` services.
pub mod v1 {
    #![allow(clippy::large_enum_variant, clippy::doc_lazy_continuation)]
    include!(concat!(env!("OUT_DIR"), "/descrl.v1.rs"));
}

pub mod spec;
pub mod tensor;

pub use v1::*;

#[cfg(test)]
mod tests {
    use super::v1::*;
    use prost::Message;

    #[test]
    fn segment_round_trips_through_bytes() {
        let seg = Segment {
            actor_id: 3,
            segment_id: 7,
            policy_version: 11,
            steps: 2,
            num_envs: 1,
            actions: Some(Tensor {
                dtype: Dtype::I64 as i32,
                shape: vec![2, 1],
                bytes: bytes::Bytes::from_static(&[1, 0, 0, 0, 0, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0]),
            }),
            ..Default::default()
        };
        let buf = seg.encode_to_vec();
        let back = Segment::decode(buf.as_slice()).expect("decodes");
        assert_eq!(back, seg);
        assert_eq!(back.actions.expect("actions").dtype(), Dtype::I64);
    }

    #[test]
    fn unknown_enum_values_read_as_unspecified() {
        let t = Tensor {
            dtype: 99,
            ..Default::default()
        };
        // prost maps unknown values to the default through the getter.
        assert_eq!(t.dtype(), Dtype::Unspecified);
    }
}
