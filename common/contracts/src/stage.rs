//! Pipeline stages.

/// Number of pipeline stages (length of the per-stage stamp arrays).
pub const STAGES: usize = 6;

/// A pipeline stage; also the id of the process that runs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u32)]
pub enum Stage {
    /// Frame source (synthetic scene or replay).
    Sensor = 0,
    /// Backbone, FPN and the perception decoder.
    Perception = 1,
    /// Drive-path predictor.
    DrivePath = 2,
    /// Longitudinal planning and hierarchical selection.
    Longitudinal = 3,
    /// Safe stop and PID control.
    Control = 4,
    /// Simulated vehicle (kinematic bicycle).
    Vehicle = 5,
}

impl Stage {
    /// Every stage in pipeline order.
    pub const ALL: [Stage; STAGES] = [
        Stage::Sensor,
        Stage::Perception,
        Stage::DrivePath,
        Stage::Longitudinal,
        Stage::Control,
        Stage::Vehicle,
    ];

    /// Index into per-stage arrays.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The stage with this index.
    pub fn from_index(i: usize) -> Option<Stage> {
        Self::ALL.get(i).copied()
    }

    /// Snake-case name, as in the configuration (`drive_path`).
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Sensor => "sensor",
            Stage::Perception => "perception",
            Stage::DrivePath => "drive_path",
            Stage::Longitudinal => "longitudinal",
            Stage::Control => "control",
            Stage::Vehicle => "vehicle",
        }
    }

    /// Name of the stage's binary (`aligndrive-drive-path`).
    pub const fn binary(self) -> &'static str {
        match self {
            Stage::Sensor => "aligndrive-sensor",
            Stage::Perception => "aligndrive-perception",
            Stage::DrivePath => "aligndrive-drive-path",
            Stage::Longitudinal => "aligndrive-longitudinal",
            Stage::Control => "aligndrive-control",
            Stage::Vehicle => "aligndrive-vehicle",
        }
    }

    /// Whether the stage is on the safety path (never restarted silently).
    pub const fn is_safety_path(self) -> bool {
        matches!(self, Stage::Control | Stage::Vehicle)
    }

    /// Parses the snake-case name.
    pub fn from_name(s: &str) -> Option<Stage> {
        Self::ALL.into_iter().find(|st| st.name() == s)
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for (i, s) in Stage::ALL.into_iter().enumerate() {
            assert_eq!(s.index(), i);
            assert_eq!(Stage::from_index(i), Some(s));
            assert_eq!(Stage::from_name(s.name()), Some(s));
            assert!(s.binary().starts_with("aligndrive-"));
        }
        assert!(Stage::Control.is_safety_path() && !Stage::Perception.is_safety_path());
    }
}
