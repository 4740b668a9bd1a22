//! Protobuf messages of the episode format and their schema descriptors.
//!
//! Images use Foxglove's well-known `foxglove.RawImage` so Foxglove and Rerun's MCAP
//! import show them as images; everything else numeric is a `modar.Tensor` (dtype, shape,
//! little-endian bytes), which round-trips losslessly. The schemas are written into each
//! file as a serialised `FileDescriptorSet`, as the MCAP protobuf profile asks.

use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

/// google.protobuf.Timestamp
#[derive(Clone, PartialEq, prost::Message)]
pub struct Timestamp {
    #[prost(int64, tag = "1")]
    pub seconds: i64,
    #[prost(int32, tag = "2")]
    pub nanos: i32,
}

/// foxglove.RawImage
#[derive(Clone, PartialEq, prost::Message)]
pub struct RawImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "7")]
    pub frame_id: String,
    #[prost(fixed32, tag = "2")]
    pub width: u32,
    #[prost(fixed32, tag = "3")]
    pub height: u32,
    /// `rgb8` or `32FC1` here.
    #[prost(string, tag = "4")]
    pub encoding: String,
    /// Bytes per row.
    #[prost(fixed32, tag = "5")]
    pub step: u32,
    #[prost(bytes = "vec", tag = "6")]
    pub data: Vec<u8>,
}

/// modar.Tensor: a dense little-endian tensor.
#[derive(Clone, PartialEq, prost::Message)]
pub struct TensorMsg {
    /// `f32` is the only dtype written today.
    #[prost(string, tag = "1")]
    pub dtype: String,
    #[prost(uint32, repeated, tag = "2")]
    pub shape: Vec<u32>,
    #[prost(bytes = "vec", tag = "3")]
    pub data: Vec<u8>,
}

fn field(name: &str, number: i32, ty: Type, type_name: Option<&str>, repeated: bool) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.into()),
        number: Some(number),
        label: Some(if repeated { Label::Repeated } else { Label::Optional } as i32),
        r#type: Some(ty as i32),
        type_name: type_name.map(Into::into),
        json_name: Some(name.into()),
        ..Default::default()
    }
}

fn file(name: &str, package: &str, deps: &[&str], message: DescriptorProto) -> FileDescriptorProto {
    FileDescriptorProto {
        name: Some(name.into()),
        package: Some(package.into()),
        dependency: deps.iter().map(|d| d.to_string()).collect(),
        message_type: vec![message],
        syntax: Some("proto3".into()),
        ..Default::default()
    }
}

fn timestamp_file() -> FileDescriptorProto {
    file(
        "google/protobuf/timestamp.proto",
        "google.protobuf",
        &[],
        DescriptorProto {
            name: Some("Timestamp".into()),
            field: vec![field("seconds", 1, Type::Int64, None, false), field("nanos", 2, Type::Int32, None, false)],
            ..Default::default()
        },
    )
}

/// Serialised `FileDescriptorSet` of `foxglove.RawImage`.
pub fn raw_image_schema() -> Vec<u8> {
    let raw = file(
        "foxglove/RawImage.proto",
        "foxglove",
        &["google/protobuf/timestamp.proto"],
        DescriptorProto {
            name: Some("RawImage".into()),
            field: vec![
                field("timestamp", 1, Type::Message, Some(".google.protobuf.Timestamp"), false),
                field("frame_id", 7, Type::String, None, false),
                field("width", 2, Type::Fixed32, None, false),
                field("height", 3, Type::Fixed32, None, false),
                field("encoding", 4, Type::String, None, false),
                field("step", 5, Type::Fixed32, None, false),
                field("data", 6, Type::Bytes, None, false),
            ],
            ..Default::default()
        },
    );
    FileDescriptorSet { file: vec![timestamp_file(), raw] }.encode_to_vec()
}

/// Serialised `FileDescriptorSet` of `modar.Tensor`.
pub fn tensor_schema() -> Vec<u8> {
    let t = file(
        "modar/Tensor.proto",
        "modar",
        &[],
        DescriptorProto {
            name: Some("Tensor".into()),
            field: vec![
                field("dtype", 1, Type::String, None, false),
                field("shape", 2, Type::Uint32, None, true),
                field("data", 3, Type::Bytes, None, false),
            ],
            ..Default::default()
        },
    );
    FileDescriptorSet { file: vec![t] }.encode_to_vec()
}

pub fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

pub fn bytes_f32(bytes: &[u8]) -> Option<Vec<f32>> {
    if !bytes.len().is_multiple_of(4) {
        return None;
    }
    Some(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}
