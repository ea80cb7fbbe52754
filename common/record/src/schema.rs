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
use aligndrive_contracts::{
    FrameHeader, PipelineId, SCHEMA_VERSION, TensorLayout, Topic, TopicQos, Validity,
};
use iceoryx2::service::static_config::message_type_details::{TypeDetail, TypeVariant};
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

/// The JSON description of a tensor layout: id, words and each tensor's name, dtype (and its
/// code in [`aligndrive_contracts::TensorDesc::dtype`]), shape and place (in 4-byte words from the payload's start). Tools decode payloads from this.
pub fn layout_json(layout: &TensorLayout) -> Value {
    let tensors: Vec<Value> = layout
        .specs()
        .iter()
        .map(|s| {
            json!({
                "name": s.name,
                "dtype": s.dtype.name(),
                "dtype_code": s.dtype.code(),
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

/// The iceoryx2 side of a topic: the full service name, the payload and user-header type
/// details its ports declare ([`aligndrive_ipc::types::message_types`]), the QoS the
/// pipeline's processes open it with and the event ids of its event service (same name).
fn ipc_json(topic: Topic, cfg: &Config) -> Result<Value, RecordError> {
    let types = aligndrive_ipc::types::message_types(topic)
        .ok_or(RecordError::NotRecordable(topic.key()))?;
    let detail = |d: &TypeDetail| {
        json!({
            "type_name": d.type_name().to_string(),
            "size": d.size(),
            "alignment": d.alignment(),
            "variant": match d.variant() {
                TypeVariant::Dynamic => "dynamic",
                TypeVariant::FixedSize => "fixed_size",
            },
        })
    };
    let q = TopicQos::new(topic, cfg).map_err(|e| RecordError::Layout {
        topic: topic.key(),
        detail: e.to_string(),
    })?;
    use aligndrive_ipc::event_ids;
    Ok(json!({
        "service": topic.service_name(&cfg.runtime.service_prefix),
        "payload_type": detail(&types.payload),
        "user_header_type": detail(&types.user_header),
        "max_publishers": q.max_publishers,
        "max_subscribers": q.max_subscribers,
        "observer_slots": Topic::OBSERVERS,
        "subscriber_buffer": q.buffer,
        "subscriber_borrowed": q.borrowed,
        "slice_len": q.slice_len,
        "deadline_ms": q.deadline.map(|d| d.as_millis() as u64),
        "max_age_ms": q.max_age.map(|d| d.as_millis() as u64),
        "event_ids": {
            "data": event_ids::DATA,
            "notifier_created": event_ids::CREATED,
            "notifier_dropped": event_ids::DROPPED,
            "notifier_dead": event_ids::DEAD,
        },
    }))
}

/// The contract of every data topic under `cfg`, one document (`aligndrive contracts --json`,
/// read by the Python client in `tools/python`): per topic the recorder's schema
/// ([`schema_json`]: header fields, tensor layout or struct fields) plus its iceoryx2 side
/// (service name, type details, QoS, event ids); the effective iceoryx2 configuration (the
/// file's TOML with the run's prefix applied: root path and prefix decide where the segments
/// live); the pipeline identity every header carries; and the validity bit names.
pub fn contract_json(cfg: &Config) -> Result<Value, RecordError> {
    let mut topics = serde_json::Map::new();
    for t in Topic::DATA {
        let mut doc = schema_json(t, cfg)?;
        doc["ipc"] = ipc_json(t, cfg)?;
        topics.insert(t.key().to_string(), doc);
    }
    let iox = aligndrive_ipc::startup::iceoryx2_config(cfg)
        .map_err(|e| RecordError::Ipc(e.to_string()))?;
    let iox_toml = toml::to_string(&iox)
        .map_err(|e| RecordError::Ipc(format!("cannot write the iceoryx2 configuration: {e}")))?;
    let id = PipelineId::of(cfg).map_err(|e| RecordError::Ipc(e.to_string()))?;
    let validity: serde_json::Map<String, Value> = Validity::NAMES
        .iter()
        .map(|(bit, name)| (name.to_string(), json!(bit)))
        .collect();
    Ok(json!({
        "schema_version": SCHEMA_VERSION,
        "service_prefix": cfg.runtime.service_prefix,
        "iceoryx2": {
            "root_path": iox.global.root_path().to_string(),
            "prefix": iox.global.prefix.to_string(),
            "config_toml": iox_toml,
        },
        "identity": {
            "config_hash": format!("{:#018x}", id.config),
            "weights_hash": format!("{:#018x}", id.weights),
        },
        "validity_bits": validity,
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

    #[test]
    fn the_contract_document_names_services_types_and_the_iceoryx2_config() {
        let mut cfg = Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap();
        cfg.runtime.service_prefix = "doc-x".into();
        cfg.runtime.iceoryx2_prefix = Some("iox2_doc_".into());
        let d = contract_json(&cfg).unwrap();
        assert_eq!(d["topics"].as_object().unwrap().len(), Topic::DATA.len());
        let plan = &d["topics"]["longitudinal/plan"];
        // The recorder's schema, unchanged, plus the iceoryx2 side.
        let mut schema = plan.clone();
        schema.as_object_mut().unwrap().remove("ipc");
        assert_eq!(schema, schema_json(Topic::Plan, &cfg).unwrap());
        let ipc = &plan["ipc"];
        assert_eq!(ipc["service"], json!("doc-x/longitudinal/plan"));
        assert_eq!(ipc["payload_type"]["type_name"], json!("f32"));
        assert_eq!(ipc["payload_type"]["variant"], json!("dynamic"));
        assert_eq!(
            ipc["user_header_type"]["size"],
            json!(size_of::<FrameHeader>())
        );
        assert_eq!(
            ipc["slice_len"],
            json!(TensorLayout::plan(&cfg).unwrap().len())
        );
        let cmd = &d["topics"]["control/command"]["ipc"]["payload_type"];
        assert_eq!(cmd["variant"], json!("fixed_size"));
        assert_eq!(
            cmd["size"],
            json!(size_of::<aligndrive_contracts::messages::ControlCommand>())
        );
        assert_eq!(d["iceoryx2"]["prefix"], json!("iox2_doc_"));
        // The embedded TOML is the configuration the processes load, prefix included.
        let back: iceoryx2::config::Config =
            toml::from_str(d["iceoryx2"]["config_toml"].as_str().unwrap()).unwrap();
        assert_eq!(
            back,
            aligndrive_ipc::startup::iceoryx2_config(&cfg).unwrap()
        );
        let id = PipelineId::of(&cfg).unwrap();
        assert_eq!(
            d["identity"]["config_hash"],
            json!(format!("{:#018x}", id.config))
        );
        assert_eq!(d["validity_bits"]["stale"], json!(Validity::STALE));
    }
}
