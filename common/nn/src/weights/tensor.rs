//! The fp32 tensor every load returns, and how the generator initialises one.

use std::sync::Arc;

///
/// `data` is an `Arc<[f32]>` so checkpoint tensors, aliased modules and the generator's record share
/// one buffer; clone is cheap.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Row-major values; `data.len() == shape.iter().product()`.
    pub data: Arc<[f32]>,
}

impl Tensor {
    /// A tensor of zeros with the given shape.
    pub fn zeros(shape: &[usize]) -> Self {
        let n = shape.iter().product();
        Self {
            shape: shape.to_vec(),
            data: vec![0.0; n].into(),
        }
    }

    /// Builds a tensor from values; `None` if `data.len()` does not match the shape.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Option<Self> {
        (shape.iter().product::<usize>() == data.len()).then(|| Self {
            shape: shape.to_vec(),
            data: data.into(),
        })
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The values as a slice.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }
}

/// How the generator initialises a tensor (ignored by the checkpoint backend).
#[derive(Clone, Debug, PartialEq)]
pub enum Init {
    /// N(0, 2/fan_in) — conv weights followed by ReLU.
    KaimingNormal {
        /// Fan-in (in_channels·kh·kw, or in_features).
        fan_in: usize,
    },
    /// U(-bound, bound) — torch's Linear default uses `bound = 1/sqrt(fan_in)` for weight and bias.
    Uniform {
        /// Half-width of the interval.
        bound: f32,
    },
    /// U(low, high) — e.g. BN running variances (must stay positive).
    UniformRange {
        /// Lower end.
        low: f32,
        /// Upper end.
        high: f32,
    },
    /// Every element equals the value.
    Constant(f32),
    /// N(mean, std²) — e.g. LN/BN gains with `mean: 1.0, std: 0.1`.
    Normal {
        /// Mean.
        mean: f32,
        /// Standard deviation.
        std: f32,
    },
    /// Explicit values computed by the caller (e.g. anchors); length must match the shape.
    Values(Vec<f32>),
}

impl Init {
    /// Torch's default Linear init for `fan_in` inputs: `Uniform { bound: 1/sqrt(fan_in) }`.
    pub fn linear(fan_in: usize) -> Self {
        Init::Uniform {
            bound: 1.0 / (fan_in.max(1) as f32).sqrt(),
        }
    }
}
