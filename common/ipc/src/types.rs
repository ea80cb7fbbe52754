//! The iceoryx2 message type details of the data topics: the payload and user-header types
//! their publishers and subscribers declare (type name, size, alignment, fixed-size or
//! slice), exactly as iceoryx2 derives them from the Rust types [`crate::TensorPublisher`]
//! and [`crate::FixedPublisher`] use. A process in another language (the Python client under
//! `tools/python`) must declare the same details, or opening the service fails with
//! `IncompatibleTypes`.

use aligndrive_contracts::messages::{ControlCommand, VehicleState};
use aligndrive_contracts::{FrameHeader, PayloadKind, Topic};
use iceoryx2::service::static_config::message_type_details::{TypeDetail, TypeVariant};

/// The type details one topic's services are opened with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MessageTypes {
    /// The payload: `f32` with [`TypeVariant::Dynamic`] for tensor topics (a `[f32]` slice),
    /// the message struct with [`TypeVariant::FixedSize`] otherwise.
    pub payload: TypeDetail,
    /// The user header: [`FrameHeader`], fixed size.
    pub user_header: TypeDetail,
}

/// The type details of a data topic ([`Topic::DATA`]); `None` for the other topics.
pub fn message_types(topic: Topic) -> Option<MessageTypes> {
    let payload = match (topic, topic.payload()) {
        (_, PayloadKind::Tensors) => TypeDetail::new::<f32>(TypeVariant::Dynamic),
        (Topic::Command, _) => TypeDetail::new::<ControlCommand>(TypeVariant::FixedSize),
        (Topic::VehicleState, _) => TypeDetail::new::<VehicleState>(TypeVariant::FixedSize),
        _ => return None,
    };
    Some(MessageTypes {
        payload,
        user_header: TypeDetail::new::<FrameHeader>(TypeVariant::FixedSize),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn data_topics_declare_their_rust_types() {
        let plan = message_types(Topic::Plan).unwrap();
        assert_eq!(plan.payload.type_name().to_string(), "f32");
        assert_eq!(plan.payload.variant(), TypeVariant::Dynamic);
        assert_eq!((plan.payload.size(), plan.payload.alignment()), (4, 4));
        assert!(
            plan.user_header
                .type_name()
                .to_string()
                .starts_with("aligndrive::FrameHeader::v")
        );
        assert_eq!(plan.user_header.size(), size_of::<FrameHeader>());
        let cmd = message_types(Topic::Command).unwrap();
        assert_eq!(cmd.payload.variant(), TypeVariant::FixedSize);
        assert_eq!(cmd.payload.size(), size_of::<ControlCommand>());
        assert_eq!(cmd.payload.alignment(), align_of::<ControlCommand>());
        assert!(Topic::DATA.iter().all(|t| message_types(*t).is_some()));
        assert!(message_types(Topic::Stats).is_none());
    }
}
