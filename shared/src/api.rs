//! The coordinator's gRPC API, generated from `shared/proto/hdmi.proto` (package `hdmi.v1`).

#![allow(missing_docs, clippy::all)]

tonic::include_proto!("hdmi.v1");

/// The encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("hdmi_descriptor");
