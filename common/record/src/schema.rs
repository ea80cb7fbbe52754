//! The MCAP schema of a recorded topic: a JSON description of its contract (header fields,
//! tensor layout with its id, or the fixed struct's fields), derived from the contracts crate
//! and the configuration: the same description producer and consumer build.
//!
//! Every raw channel's message is the topic's [`aligndrive_contracts::FrameHeader`] bytes
//! followed by the payload bytes exactly as published (little-endian, `#[repr(C)]`).

use aligndrive_config::Config;
use aligndrive_contracts::fields::{
    CONTROL_COMMAND_FIELDS, Field, HEADER_FIELDS, TENSOR_DESC_FIELDS, VEHICLE_STATE_FIELDS,
};
use aligndrive_contracts::{FrameHeader, SCHEMA_VERSION, TensorLayout, Topic};
use serde_json::{Value, json};

use crate::RecordError;

/// Schema encoding of the raw channels (a custom encoding: our JSON contract description).
pub const SCHEMA_ENCODING: &str = "aligndrive-contract+json";
/// Message encoding of the raw channels: header bytes then payload bytes.
pub const MESSAGE_ENCODING: &str = "aligndrive-header+payload";

/// The recorded topics: the data topics, in pipeline order. Features only when asked.
pub fn recorded_topics(features: bool) -> Vec<Topic> {
    Topic::DATA
        .into_iter()
        .filter(|t| features || *t != Topic::Features)
        .collect()
}

/// The MCAP topic name of a recorded topic (`/sensor/frame`).
pub fn channel_topic(topic: Topic) -> String {
    format!("/{}", topic.key())
}

/// The recorded topic with this MCAP topic name.
pub fn topic_of_channel(name: &str) -> Option<Topic> {
    Topic::DATA.into_iter().find(|t| channel_topic(*t) == name)
}

/// The schema name of a recorded topic (`aligndrive.sensor.frame.v5`).
pub fn schema_name(topic: Topic) -> String {
    format!(
        "aligndrive.{}.v{SCHEMA_VERSION}",
        topic.key().replace('/', ".")
    )
}

fn fields_json(fields: &[Field]) -> Value {
    Value::Array(
        fields
            .iter()
            .map(|f| {
                json!({
                    "name": f.name,
                    "offset": f.offset,
                    "type": f.ty.name(),
                    "count": f.count,
                })
            })
            .collect(),
    )
}

/// The JSON description of a tensor layout: id, words and each tensor's name, dtype, shape
/// and place (in 4-byte words from the payload's start). Tools decode payloads from this.
pub fn layout_json(layout: &TensorLayout) -> Value {
    let tensors: Vec<Value> = layout
        .specs()
        .iter()
        .map(|s| {
            json!({
                "name": s.name,
                "dtype": s.dtype.name(),
                "shape": s.dims(),
                "offset_words": s.offset,
                "len_words": s.len,
            })
        })
        .collect();
    json!({
        "layout_id": format!("{:#018x}", layout.id()),
        "words": layout.len(),
        "tensors": tensors,
    })
}

/// The schema document of `topic` under `cfg`.
pub fn schema_json(topic: Topic, cfg: &Config) -> Result<Value, RecordError> {
    let payload = match topic.layout(cfg) {
        Some(l) => {
            let l = l.map_err(|e| RecordError::Layout {
                topic: topic.key(),
                detail: e.to_string(),
            })?;
            let mut v = layout_json(&l);
            v["kind"] = json!("tensors");
            v
        }
        None => {
            let (name, fields): (&str, &[Field]) = match topic {
                Topic::Command => ("ControlCommand", &CONTROL_COMMAND_FIELDS),
                Topic::VehicleState => ("VehicleState", &VEHICLE_STATE_FIELDS),
                other => return Err(RecordError::NotRecordable(other.key())),
            };
            let bytes: usize = fields.iter().map(Field::bytes).sum();
            json!({ "kind": "struct", "type": name, "bytes": bytes, "fields": fields_json(fields) })
        }
    };
    Ok(json!({
        "topic": topic.key(),
        "schema_version": SCHEMA_VERSION,
        "producer": topic.producer().map(|s| s.name()),
        "message": "FrameHeader bytes, then the payload bytes as published (little-endian)",
        "header": {
            "type": "FrameHeader",
            "bytes": size_of::<FrameHeader>(),
            "fields": fields_json(&HEADER_FIELDS),
            "tensor_desc": fields_json(&TENSOR_DESC_FIELDS),
        },
        "payload": payload,
    }))
}

/// The layout description of every tensor topic and fixed payload under `cfg`, one document
/// (`aligndrive layout --json`, read by the Python client).
pub fn contract_json(cfg: &Config) -> Result<Value, RecordError> {
    let mut topics = serde_json::Map::new();
    for t in Topic::DATA {
        topics.insert(t.key().to_string(), schema_json(t, cfg)?);
    }
    Ok(json!({
        "schema_version": SCHEMA_VERSION,
        "service_prefix": cfg.runtime.service_prefix,
        "topics": topics,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemas_describe_the_contract() {
        let cfg = Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap();
        let s = schema_json(Topic::Plan, &cfg).unwrap();
        let l = TensorLayout::plan(&cfg).unwrap();
        assert_eq!(s["payload"]["words"], json!(l.len()));
        assert_eq!(
            s["payload"]["tensors"].as_array().unwrap().len(),
            l.specs().len()
        );
        assert_eq!(
            s["payload"]["layout_id"],
            json!(format!("{:#018x}", l.id()))
        );
        assert_eq!(s["header"]["bytes"], json!(size_of::<FrameHeader>()));
        let c = schema_json(Topic::Command, &cfg).unwrap();
        assert_eq!(
            c["payload"]["bytes"],
            json!(size_of::<aligndrive_contracts::messages::ControlCommand>())
        );
        assert!(schema_json(Topic::Stats, &cfg).is_err());
        assert_eq!(topic_of_channel("/longitudinal/plan"), Some(Topic::Plan));
        assert!(!recorded_topics(false).contains(&Topic::Features));
    }
}
