//! The `e3pose.v1` wire types and services, generated from
//! `proto/e3pose/v1/e3pose.proto`, plus the encoded FileDescriptorSet that
//! serves gRPC reflection and names the MCAP schemas, and the one conversion
//! between them and the domain types of `e3pose-core` ([`convert`]).

pub mod v1 {
    #![allow(clippy::all, missing_debug_implementations)]
    tonic::include_proto!("e3pose.v1");
}

/// The FileDescriptorSet of every e3pose .proto file (encoded).
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/e3pose_descriptor.bin"));

/// Between the wire and the domain: the one copy of every conversion.
pub mod convert;
