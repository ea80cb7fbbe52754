//! Field tables of the `#[repr(C)]` messages: name, byte offset, element type and count of
//! every field, so that tools (the MCAP recorder's schemas, the Python client, replay) read a
//! header or a fixed payload generically, by name, from the same description the Rust types
//! have. A unit test checks that each table covers its type's bytes exactly, so a field added
//! to a message without its row here fails the build's tests.

use std::mem::offset_of;

use crate::messages::{ControlCommand, VehicleState};
use crate::{FrameHeader, STAGES, TensorDesc};

/// Element type of a message field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldType {
    /// `u32`.
    U32,
    /// `u64`.
    U64,
    /// `f32`.
    F32,
    /// `f64`.
    F64,
    /// An array of [`TensorDesc`] (its own table: [`TENSOR_DESC_FIELDS`]).
    TensorDesc,
}

impl FieldType {
    /// Bytes of one element.
    pub fn size(self) -> usize {
        match self {
            FieldType::U32 | FieldType::F32 => 4,
            FieldType::U64 | FieldType::F64 => 8,
            FieldType::TensorDesc => size_of::<TensorDesc>(),
        }
    }

    /// The name tools use (numpy's little-endian dtype strings for numbers).
    pub fn name(self) -> &'static str {
        match self {
            FieldType::U32 => "<u4",
            FieldType::U64 => "<u8",
            FieldType::F32 => "<f4",
            FieldType::F64 => "<f8",
            FieldType::TensorDesc => "TensorDesc",
        }
    }
}

/// One field of a `#[repr(C)]` message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    /// Field name, as in the Rust type.
    pub name: &'static str,
    /// Byte offset in the message.
    pub offset: usize,
    /// Element type.
    pub ty: FieldType,
    /// Elements (1 for a scalar).
    pub count: usize,
}

impl Field {
    /// Bytes the field occupies.
    pub fn bytes(&self) -> usize {
        self.ty.size() * self.count
    }

    /// The field's value in `msg` (the message's bytes) as `f64`s, `None` if `msg` is too
    /// short or the field is a [`FieldType::TensorDesc`] array. Integers above 2⁵³ lose
    /// precision; use [`Field::read_u64`] for stamps.
    pub fn read_f64(&self, msg: &[u8], out: &mut Vec<f64>) -> Option<()> {
        out.clear();
        let b = msg.get(self.offset..self.offset + self.bytes())?;
        for c in b.chunks_exact(self.ty.size()) {
            out.push(match self.ty {
                FieldType::U32 => f64::from(u32::from_le_bytes(c.try_into().ok()?)),
                FieldType::U64 => u64::from_le_bytes(c.try_into().ok()?) as f64,
                FieldType::F32 => f64::from(f32::from_le_bytes(c.try_into().ok()?)),
                FieldType::F64 => f64::from_le_bytes(c.try_into().ok()?),
                FieldType::TensorDesc => return None,
            });
        }
        Some(())
    }

    /// Element `i` of an integer field, exactly.
    pub fn read_u64(&self, msg: &[u8], i: usize) -> Option<u64> {
        let at = self.offset + i * self.ty.size();
        match self.ty {
            FieldType::U32 if i < self.count => Some(u64::from(u32::from_le_bytes(
                msg.get(at..at + 4)?.try_into().ok()?,
            ))),
            FieldType::U64 if i < self.count => {
                Some(u64::from_le_bytes(msg.get(at..at + 8)?.try_into().ok()?))
            }
            _ => None,
        }
    }
}

macro_rules! field {
    ($t:ty, $name:ident, $ty:ident, $count:expr) => {
        Field {
            name: stringify!($name),
            offset: offset_of!($t, $name),
            ty: FieldType::$ty,
            count: $count,
        }
    };
}

/// The fields of [`FrameHeader`].
pub const HEADER_FIELDS: [Field; 18] = [
    field!(FrameHeader, schema_version, U32, 1),
    field!(FrameHeader, producer, U32, 1),
    field!(FrameHeader, frame_id, U64, 1),
    field!(FrameHeader, sensor_time_ns, U64, 1),
    field!(FrameHeader, sim_time_ns, U64, 1),
    field!(FrameHeader, publish_time_ns, U64, 1),
    field!(FrameHeader, stage_start_ns, U64, STAGES),
    field!(FrameHeader, stage_end_ns, U64, STAGES),
    field!(FrameHeader, stage_publish_ns, U64, STAGES),
    field!(FrameHeader, validity, U32, 1),
    field!(FrameHeader, n_tensors, U32, 1),
    field!(FrameHeader, layout_id, U64, 1),
    field!(FrameHeader, config_hash, U64, 1),
    field!(FrameHeader, weights_hash, U64, 1),
    field!(FrameHeader, ego, F32, 4),
    field!(FrameHeader, learn, U32, 1),
    field!(FrameHeader, reserved, U32, 1),
    field!(FrameHeader, tensors, TensorDesc, crate::MAX_TENSORS),
];

/// The fields of [`TensorDesc`].
pub const TENSOR_DESC_FIELDS: [Field; 7] = [
    field!(TensorDesc, offset, U64, 1),
    field!(TensorDesc, len, U64, 1),
    field!(TensorDesc, shape, U32, 4),
    field!(TensorDesc, rank, U32, 1),
    field!(TensorDesc, index, U32, 1),
    field!(TensorDesc, dtype, U32, 1),
    field!(TensorDesc, reserved, U32, 1),
];

/// The fields of [`ControlCommand`].
pub const CONTROL_COMMAND_FIELDS: [Field; 11] = [
    field!(ControlCommand, steer, F32, 1),
    field!(ControlCommand, throttle, F32, 1),
    field!(ControlCommand, brake, F32, 1),
    field!(ControlCommand, accel, F32, 1),
    field!(ControlCommand, target_speed, F32, 1),
    field!(ControlCommand, mode, U32, 1),
    field!(ControlCommand, reason, U32, 1),
    field!(ControlCommand, law_step, U32, 1),
    field!(ControlCommand, plan_frame_id, U64, 1),
    field!(ControlCommand, vehicle, F32, 4),
    field!(ControlCommand, law_plan_frame_id, U64, 1),
];

/// The fields of [`VehicleState`].
pub const VEHICLE_STATE_FIELDS: [Field; 12] = [
    field!(VehicleState, x, F32, 1),
    field!(VehicleState, y, F32, 1),
    field!(VehicleState, yaw, F32, 1),
    field!(VehicleState, speed, F32, 1),
    field!(VehicleState, accel, F32, 1),
    field!(VehicleState, steer_angle, F32, 1),
    field!(VehicleState, yaw_rate, F32, 1),
    field!(VehicleState, standstill, U32, 1),
    field!(VehicleState, odometer, F64, 1),
    field!(VehicleState, command_frame_id, U64, 1),
    field!(VehicleState, command_mode, U32, 1),
    field!(VehicleState, _pad, U32, 1),
];

/// The field called `name` in `fields`.
pub fn find(fields: &'static [Field], name: &str) -> Option<&'static Field> {
    fields.iter().find(|f| f.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows tile the type: each starts where the previous ended, the last ends at its size.
    fn tiles(fields: &[Field], size: usize) {
        let mut at = 0;
        for f in fields {
            assert_eq!(
                f.offset, at,
                "field `{}` does not follow the previous one",
                f.name
            );
            at += f.bytes();
        }
        assert_eq!(at, size, "the table does not cover the type");
    }

    #[test]
    fn tables_cover_their_types_exactly() {
        tiles(&HEADER_FIELDS, size_of::<FrameHeader>());
        tiles(&TENSOR_DESC_FIELDS, size_of::<TensorDesc>());
        tiles(&CONTROL_COMMAND_FIELDS, size_of::<ControlCommand>());
        tiles(&VEHICLE_STATE_FIELDS, size_of::<VehicleState>());
    }

    #[test]
    fn fields_read_back_what_the_type_holds() {
        let mut h = FrameHeader::new(crate::Stage::Longitudinal, 42, 7);
        h.ego = [1.0, 2.0, 0.5, 3.0];
        h.stage_end_ns[2] = 99;
        h.learn = 1;
        let b = bytemuck::bytes_of(&h);
        let f = |n| find(&HEADER_FIELDS, n).unwrap();
        assert_eq!(f("frame_id").read_u64(b, 0), Some(42));
        assert_eq!(f("stage_end_ns").read_u64(b, 2), Some(99));
        assert_eq!(f("producer").read_u64(b, 0), Some(3));
        assert_eq!(f("learn").read_u64(b, 0), Some(1));
        let mut v = Vec::new();
        f("ego").read_f64(b, &mut v).unwrap();
        assert_eq!(v, [1.0, 2.0, 0.5, 3.0]);
        assert!(f("tensors").read_f64(b, &mut v).is_none());
        assert!(f("frame_id").read_u64(&b[..8], 0).is_none());
    }
}
