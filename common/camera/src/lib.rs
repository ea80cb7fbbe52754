//! The cameras of AlignDrive-RT: the one camera rig, the native frame, and the official
//! agent's preprocessing of the native frames into the network input.
//!
//! * [`rig`]: the official six cameras (order, mounts, `lidar2cam`, intrinsics) and their
//!   lidar-to-image projections, on nalgebra; every process that needs a camera uses it.
//! * [`jpeg`], [`resize`], [`normalize`]: the steps of the official preprocessing (JPEG
//!   round trip at quality 20, Pillow's antialiased bicubic resize, crop + BGR->RGB +
//!   normalisation); [`transform`]: the matching projection update.
//! * [`Preprocessor`]: all of them for every camera, into caller-owned buffers.
//!
//! Sources: `leaderboard/team_code/aligndrive_b2d_agent.py` (`AlignDriveAgent.sensors`,
//! `setup`, `tick`, `get_augmentation`) and `projects_sp/mmdet3d_plugin/datasets/pipelines/`
//! (`augment.py ResizeCropFlipImage`, `transform.py NormalizeMultiviewImage`,
//! `NuScenesSparse4DAdaptor`) of the official repository; `docs/camera-input.md`.
#![deny(missing_docs)]

pub mod jpeg;
pub mod normalize;
pub mod preprocess;
pub mod resize;
pub mod rig;
pub mod transform;

pub use preprocess::{PreprocessError, Preprocessor};
pub use rig::{Camera, CameraName, CameraRig, OFFICIAL_ORDER, RigError};
pub use transform::ImageTransform;
