//! The generated protobuf and gRPC code for `vips.v1`. gRPC types stay at the server's edge:
//! [`crate::convert`] turns them into `models` types and back.

#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("vips.v1");

/// The encoded file descriptor set of `vips.v1`, served by gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("vips_v1_descriptor");
