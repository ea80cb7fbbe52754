//! Reading the safetensors fixtures the torch reference exports (`tests/reference/export*.py`).

use std::collections::HashMap;
use std::path::Path;

use safetensors::SafeTensors;
use safetensors::tensor::Dtype;

/// A tensor read from a fixture: shape and values (f64 kept for timestamps).
#[derive(Debug, Clone)]
pub struct FixtureTensor {
    /// Shape as stored.
    pub shape: Vec<usize>,
    /// The values as f32.
    pub f32: Vec<f32>,
    /// The values as f64 (exact for F64 and F32 tensors and for integers below 2^53).
    pub f64: Vec<f64>,
}

/// Reads every F32 / F64 / I64 tensor of a safetensors file (any other dtype is an error naming
/// the tensor).
pub fn read_safetensors(path: &Path) -> Result<HashMap<String, FixtureTensor>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = HashMap::new();
    for (name, view) in st.iter() {
        let data = view.data();
        let (f32v, f64v): (Vec<f32>, Vec<f64>) = match view.dtype() {
            Dtype::F32 => {
                let v: Vec<f32> = data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                (v.clone(), v.iter().map(|&x| f64::from(x)).collect())
            }
            Dtype::F64 => {
                let v: Vec<f64> = data
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
                    .collect();
                (v.iter().map(|&x| x as f32).collect(), v)
            }
            Dtype::I64 => {
                let v: Vec<i64> = data
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
                    .collect();
                (
                    v.iter().map(|&x| x as f32).collect(),
                    v.iter().map(|&x| x as f64).collect(),
                )
            }
            other => return Err(format!("{name}: unsupported dtype {other:?}")),
        };
        out.insert(
            name.to_string(),
            FixtureTensor {
                shape: view.shape().to_vec(),
                f32: f32v,
                f64: f64v,
            },
        );
    }
    Ok(out)
}

/// Fixture tensors as `name -> (shape, values as f64)`.
pub type F64Tensors = HashMap<String, (Vec<usize>, Vec<f64>)>;

/// [`read_safetensors`] as [`F64Tensors`].
pub fn read_f64(path: &Path) -> Result<F64Tensors, String> {
    Ok(read_safetensors(path)?
        .into_iter()
        .map(|(k, t)| (k, (t.shape, t.f64)))
        .collect())
}
