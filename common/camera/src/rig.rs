//! The official camera rig: six cameras on the CARLA ego vehicle, their extrinsics to the lidar
//! frame and their pinhole intrinsics, and the lidar-to-image projection the model consumes.
//!
//! Source: `leaderboard/team_code/aligndrive_b2d_agent.py`, `AlignDriveAgent.sensors` (the
//! mounts: position, yaw, field of view, 1600x900), `AlignDriveAgent.setup` (the fixed
//! `lidar2cam` and `cam_intrinsic` tables and `lidar2img = viewpad(K) @ lidar2cam.T`) and the
//! `CAMERAS` list (the order the model sees the cameras in). The official tables are what these
//! mounts give (the unit tests compare every entry), so the rig is built from the mounts, which
//! also scale to another native size (the tiny test configuration).
//!
//! Frames: the lidar frame is x right, y forward, z up with its origin at the lidar mount
//! (`LIDAR_TOP`, CARLA ego `(-0.39, 0, 1.84)`); the camera frame is OpenCV's (x right, y down,
//! z forward); CARLA's ego frame is x forward, y right, z up, yaw positive to the right.

use aligndrive_config::Config;
use nalgebra::{Matrix3, Matrix4, Vector3};

/// Why a rig could not be built or written.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum RigError {
    /// More cameras than the official rig has, or none.
    #[error("the official rig has 1..=6 cameras, {0} were asked for (set [model] cameras)")]
    Cameras(usize),
    /// A zero native size.
    #[error("native frame size {width}x{height} is empty (set [input] native_width/height)")]
    Size {
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
    },
    /// The output slice does not hold `[cameras, 4, 4]` floats.
    #[error("projection buffer holds {got} floats, {cameras} cameras need {want}")]
    Buffer {
        /// Floats given.
        got: usize,
        /// Floats needed.
        want: usize,
        /// Cameras of the rig.
        cameras: usize,
    },
}

/// The six cameras, in the official order (`CAMERAS` of the agent).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CameraName {
    /// `CAM_FRONT`.
    Front,
    /// `CAM_FRONT_RIGHT`.
    FrontRight,
    /// `CAM_FRONT_LEFT`.
    FrontLeft,
    /// `CAM_BACK`.
    Back,
    /// `CAM_BACK_LEFT`.
    BackLeft,
    /// `CAM_BACK_RIGHT`.
    BackRight,
}

/// The order in which the model sees the cameras (index = camera slot of every tensor).
pub const OFFICIAL_ORDER: [CameraName; 6] = [
    CameraName::Front,
    CameraName::FrontRight,
    CameraName::FrontLeft,
    CameraName::Back,
    CameraName::BackLeft,
    CameraName::BackRight,
];

/// Where a sensor sits on the CARLA ego vehicle (metres; yaw in degrees, positive to the
/// right; roll and pitch are 0 for every official camera).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    /// Forward (m).
    pub x: f64,
    /// Right (m).
    pub y: f64,
    /// Up (m).
    pub z: f64,
    /// Yaw (deg).
    pub yaw_deg: f64,
    /// Horizontal field of view (deg).
    pub fov_deg: f64,
}

/// The lidar mount (`LIDAR_TOP`): the origin of the lidar frame.
pub const LIDAR_MOUNT: Mount = Mount {
    x: -0.39,
    y: 0.0,
    z: 1.84,
    yaw_deg: 0.0,
    fov_deg: 0.0,
};

/// The native frame size of the official cameras.
pub const OFFICIAL_SIZE: (usize, usize) = (1600, 900);

impl CameraName {
    /// The official sensor id (`CAM_FRONT`, ...).
    pub fn id(self) -> &'static str {
        match self {
            Self::Front => "CAM_FRONT",
            Self::FrontRight => "CAM_FRONT_RIGHT",
            Self::FrontLeft => "CAM_FRONT_LEFT",
            Self::Back => "CAM_BACK",
            Self::BackLeft => "CAM_BACK_LEFT",
            Self::BackRight => "CAM_BACK_RIGHT",
        }
    }

    /// The mount in the official `sensors()` list.
    pub fn mount(self) -> Mount {
        let m = |x, y, yaw_deg, fov_deg| Mount {
            x,
            y,
            z: 1.60,
            yaw_deg,
            fov_deg,
        };
        match self {
            Self::Front => m(0.80, 0.0, 0.0, 70.0),
            Self::FrontRight => m(0.27, 0.55, 55.0, 70.0),
            Self::FrontLeft => m(0.27, -0.55, -55.0, 70.0),
            Self::Back => m(-2.0, 0.0, 180.0, 110.0),
            Self::BackLeft => m(-0.32, -0.55, -110.0, 70.0),
            Self::BackRight => m(-0.32, 0.55, 110.0, 70.0),
        }
    }
}

/// One calibrated camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Which camera.
    pub name: CameraName,
    /// Lidar to camera, `p_cam = lidar2cam · p_lidar` (the official table stores the
    /// transpose, for row vectors).
    pub lidar2cam: Matrix4<f64>,
    /// Pinhole intrinsics of the native frame: `f = (W/2) / tan(fov/2)`, principal point at
    /// the image centre.
    pub intrinsic: Matrix3<f64>,
}

impl Camera {
    /// The camera `name` of the official rig, for native frames of `width` x `height`.
    pub fn official(name: CameraName, width: usize, height: usize) -> Self {
        let m = name.mount();
        let (s, c) = m.yaw_deg.to_radians().sin_cos();
        // Camera axes in the lidar frame (x right = CARLA y, y forward = CARLA x, z up).
        let right = Vector3::new(c, -s, 0.0);
        let down = Vector3::new(0.0, 0.0, -1.0);
        let forward = Vector3::new(s, c, 0.0);
        let centre = Vector3::new(
            m.y - LIDAR_MOUNT.y,
            m.x - LIDAR_MOUNT.x,
            m.z - LIDAR_MOUNT.z,
        );
        let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
        let t = -(r * centre);
        let mut lidar2cam = Matrix4::identity();
        lidar2cam.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        lidar2cam.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        let (w, h) = (width as f64, height as f64);
        let f = 0.5 * w / (0.5 * m.fov_deg.to_radians()).tan();
        let intrinsic = Matrix3::new(f, 0.0, 0.5 * w, 0.0, f, 0.5 * h, 0.0, 0.0, 1.0);
        Self {
            name,
            lidar2cam,
            intrinsic,
        }
    }

    /// Lidar to native image pixels: `viewpad(K) · lidar2cam` (official
    /// `viewpad @ lidar2cam.T`); `(u, v) = (p₀ / p₂, p₁ / p₂)`.
    pub fn lidar2img(&self) -> Matrix4<f64> {
        let mut viewpad = Matrix4::identity();
        viewpad
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&self.intrinsic);
        viewpad * self.lidar2cam
    }
}

/// The cameras the model sees, in the official order, for one native frame size.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraRig {
    cameras: Vec<Camera>,
    width: usize,
    height: usize,
}

impl CameraRig {
    /// The first `cameras` cameras of the official rig at native size `width` x `height`.
    pub fn official(cameras: usize, width: usize, height: usize) -> Result<Self, RigError> {
        if cameras == 0 || cameras > OFFICIAL_ORDER.len() {
            return Err(RigError::Cameras(cameras));
        }
        if width == 0 || height == 0 {
            return Err(RigError::Size { width, height });
        }
        Ok(Self {
            cameras: OFFICIAL_ORDER[..cameras]
                .iter()
                .map(|n| Camera::official(*n, width, height))
                .collect(),
            width,
            height,
        })
    }

    /// The rig of a configuration: `[model] cameras`, `[input]` native size.
    pub fn from_config(cfg: &Config) -> Result<Self, RigError> {
        Self::official(
            cfg.model.cameras,
            cfg.input.native_width,
            cfg.input.native_height,
        )
    }

    /// The cameras, in slot order.
    pub fn cameras(&self) -> &[Camera] {
        &self.cameras
    }

    /// Native frame size `(width, height)`.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Writes every camera's [`Camera::lidar2img`] into `out`, row-major `[cameras, 4, 4]`
    /// (the frame's `projection` tensor).
    pub fn write_projections(&self, out: &mut [f32]) -> Result<(), RigError> {
        let want = self.cameras.len() * 16;
        if out.len() != want {
            return Err(RigError::Buffer {
                got: out.len(),
                want,
                cameras: self.cameras.len(),
            });
        }
        for (cam, o) in self.cameras.iter().zip(out.chunks_exact_mut(16)) {
            let p = cam.lidar2img();
            for (k, v) in o.iter_mut().enumerate() {
                *v = p[(k / 4, k % 4)] as f32;
            }
        }
        Ok(())
    }

    /// The projections as a new vector (start-up use; see [`Self::write_projections`]).
    pub fn projections(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.cameras.len() * 16];
        // The length is right by construction.
        let _ = self.write_projections(&mut v);
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The official `lidar2cam` tables (row-vector form, as printed in
    /// `aligndrive_b2d_agent.py setup`), rows of the 4x4, in the official order.
    #[rustfmt::skip]
    const OFFICIAL_LIDAR2CAM: [[f64; 16]; 6] = [
        [1.0, 0.0, 0.0, 0.0,  0.0, 0.0, 1.0, 0.0,  0.0, -1.0, 0.0, 0.0,  0.0, -0.24, -1.19, 1.0],
        [0.57357644, 0.0, 0.81915204, 0.0,  -0.81915204, 0.0, 0.57357644, 0.0,
         0.0, -1.0, 0.0, 0.0,  0.22517331, -0.24, -0.82909407, 1.0],
        [0.57357644, 0.0, -0.81915204, 0.0,  0.81915204, 0.0, 0.57357644, 0.0,
         0.0, -1.0, 0.0, 0.0,  -0.22517331, -0.24, -0.82909407, 1.0],
        [-1.0, 0.0, 1.22464680e-16, 0.0,  -1.22464680e-16, 0.0, -1.0, 0.0,
         0.0, -1.0, 0.0, 0.0,  -1.97168135e-16, -0.24, -1.61, 1.0],
        [-0.34202014, 0.0, -0.93969262, 0.0,  0.93969262, 0.0, -0.34202014, 0.0,
         0.0, -1.0, 0.0, 0.0,  -0.25388956, -0.24, -0.49288953, 1.0],
        [-0.34202014, 0.0, 0.93969262, 0.0,  -0.93969262, 0.0, -0.34202014, 0.0,
         0.0, -1.0, 0.0, 0.0,  0.25388956, -0.24, -0.49288953, 1.0],
    ];

    #[test]
    fn mounts_give_the_official_tables() {
        let rig = CameraRig::official(6, 1600, 900).unwrap();
        for (cam, table) in rig.cameras().iter().zip(OFFICIAL_LIDAR2CAM) {
            let official_t = Matrix4::from_row_slice(&table);
            let d = (cam.lidar2cam - official_t.transpose()).abs().max();
            assert!(d < 1e-8, "{}: lidar2cam differs by {d}", cam.name.id());
            let f = if cam.name == CameraName::Back {
                560.16603057
            } else {
                1.14251841e+03
            };
            let k = Matrix3::new(f, 0.0, 800.0, 0.0, f, 450.0, 0.0, 0.0, 1.0);
            let dk = (cam.intrinsic - k).abs().max();
            assert!(dk < 1e-5, "{}: intrinsics differ by {dk}", cam.name.id());
        }
        let names: Vec<_> = rig.cameras().iter().map(|c| c.name.id()).collect();
        assert_eq!(
            names,
            [
                "CAM_FRONT",
                "CAM_FRONT_RIGHT",
                "CAM_FRONT_LEFT",
                "CAM_BACK",
                "CAM_BACK_LEFT",
                "CAM_BACK_RIGHT"
            ]
        );
    }

    #[test]
    fn projection_maps_points_where_the_cameras_look() {
        let rig = CameraRig::official(6, 1600, 900).unwrap();
        let project = |cam: usize, p: [f64; 3]| {
            let q = rig.cameras()[cam].lidar2img() * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0);
            (q[0] / q[2], q[1] / q[2], q[2])
        };
        // A point on the front camera's axis (lidar frame: 1.19 m behind the camera, 0.24 m
        // above it) projects to the principal point, 10 m ahead.
        let (u, v, d) = project(0, [0.0, 11.19, -0.24]);
        assert!((u - 800.0).abs() < 1e-9 && (v - 450.0).abs() < 1e-9 && (d - 10.0).abs() < 1e-9);
        // A point ahead on the right is in FRONT_RIGHT's image (slot 1), one behind the car
        // lies in front of BACK (slot 3).
        let (u, _, d) = project(1, [8.0, 6.0, 0.0]);
        assert!(d > 0.0 && (0.0..1600.0).contains(&u));
        let (_, _, d) = project(3, [0.0, -10.0, 0.0]);
        assert!(d > 0.0);
        // Points above the camera project above the image centre (v decreases upward).
        let (_, v_up, _) = project(0, [0.0, 11.19, 2.0]);
        assert!(v_up < 450.0);
    }

    #[test]
    fn projections_are_row_major_and_checked() {
        let rig = CameraRig::official(2, 320, 180).unwrap();
        let p = rig.projections();
        let m = rig.cameras()[1].lidar2img();
        assert_eq!(p[16 + 3], m[(0, 3)] as f32);
        assert_eq!(p[16 + 4], m[(1, 0)] as f32);
        // Half-size frames: half the focal length and principal point.
        assert!((rig.cameras()[0].intrinsic[(0, 0)] - 1142.51841 / 5.0).abs() < 1e-3);
        assert!(matches!(
            rig.write_projections(&mut [0.0; 16]),
            Err(RigError::Buffer { want: 32, .. })
        ));
        assert_eq!(CameraRig::official(7, 1, 1), Err(RigError::Cameras(7)));
        assert!(matches!(
            CameraRig::official(1, 0, 9),
            Err(RigError::Size { .. })
        ));
    }
}
