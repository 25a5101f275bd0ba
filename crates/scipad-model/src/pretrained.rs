//! Loading torchvision ImageNet ResNet-18/50 weights into a [`ResnetEncoder`].
//!
//! The user supplies the file (nothing is downloaded): a PyTorch state dict (`.pth` / `.pt`,
//! read by burn-store's `PytorchStore`) or a `.safetensors` file with torchvision's parameter
//! names (`conv1.weight`, `bn1.weight`, `layer1.0.conv1.weight`, `layer1.0.downsample.0.weight`,
//! `bn*.running_mean`, ...). Our encoder uses the same names (see [`crate::resnet`]) except
//! batch norm's `weight`/`bias`, which burn calls `gamma`/`beta`.
//!
//! - An encoder whose conv1 takes `k × 3` channels (6 for a frame pair) gets the RGB kernel
//!   repeated `k` times along the input channels and divided by `k`, as Monodepth2's
//!   `resnet_multiimage_input` does, so a pair of identical frames gives ImageNet's response.
//! - `fc.*`, `*.num_batches_tracked` and layers the encoder does not build (e.g. `layer4` of a
//!   frozen branch built with `num_layers = 3`) are ignored and listed in the report.
//! - Every tensor the encoder has must be in the file with the right shape; otherwise loading
//!   fails with an error naming the tensor and the file, and the encoder is left unchanged.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::store::bridge;
use burn::store::{ModuleSnapshot, ModuleStore, PytorchStore, SafetensorsStore};
use burn::tensor::{DType, TensorData};

use crate::resnet::ResnetEncoder;

/// File formats the loader reads, chosen by extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightFormat {
    /// PyTorch `torch.save` state dict (`.pth`, `.pt`, `.bin`).
    Pytorch,
    /// `.safetensors`.
    Safetensors,
}

impl WeightFormat {
    /// Format of `path` by its extension.
    pub fn from_path(path: &Path) -> Result<Self, PretrainedError> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("pth" | "pt" | "bin") => Ok(WeightFormat::Pytorch),
            Some("safetensors") => Ok(WeightFormat::Safetensors),
            _ => Err(PretrainedError::UnknownFormat {
                file: path.to_path_buf(),
            }),
        }
    }
}

/// Why pretrained weights could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum PretrainedError {
    /// The extension names no supported format.
    #[error("{file}: unknown weight file format (expected .pth, .pt, .bin or .safetensors)")]
    UnknownFormat {
        /// The file.
        file: PathBuf,
    },
    /// The file could not be opened or parsed.
    #[error("{file}: cannot read weights: {message}")]
    Read {
        /// The file.
        file: PathBuf,
        /// What the reader said.
        message: String,
    },
    /// A tensor the encoder needs is not in the file.
    #[error("{file}: tensor `{tensor}` (for encoder parameter `{target}`) is missing")]
    Missing {
        /// The file.
        file: PathBuf,
        /// torchvision name looked for.
        tensor: String,
        /// Encoder parameter it would fill.
        target: String,
    },
    /// A tensor has a shape the encoder cannot take.
    #[error(
        "{file}: tensor `{tensor}` has shape {found:?}, but encoder parameter `{target}` needs \
         {expected:?}"
    )]
    WrongShape {
        /// The file.
        file: PathBuf,
        /// torchvision name.
        tensor: String,
        /// Encoder parameter.
        target: String,
        /// Shape the encoder needs.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// A tensor's data could not be read or converted to floats.
    #[error("{file}: tensor `{tensor}`: {message}")]
    Data {
        /// The file.
        file: PathBuf,
        /// torchvision name.
        tensor: String,
        /// What went wrong.
        message: String,
    },
    /// burn-store refused to apply the prepared tensors.
    #[error("{file}: applying weights failed: {message}")]
    Apply {
        /// The file.
        file: PathBuf,
        /// burn-store's summary.
        message: String,
    },
}

/// One tensor that was loaded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadedTensor {
    /// Name in the file (torchvision).
    pub source: String,
    /// Path in the encoder.
    pub target: String,
    /// Shape written into the encoder.
    pub shape: Vec<usize>,
    /// For conv1 of a multi-image encoder: how many times the RGB kernel was repeated (and
    /// divided). 1 otherwise.
    pub repeated: usize,
}

/// What a load did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadReport {
    /// The file read.
    pub file: PathBuf,
    /// Every encoder tensor, with where it came from.
    pub loaded: Vec<LoadedTensor>,
    /// File tensors not used (fc.*, num_batches_tracked, layers not built).
    pub ignored: Vec<String>,
}

impl core::fmt::Display for LoadReport {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        writeln!(
            f,
            "{}: loaded {} tensors, ignored {}",
            self.file.display(),
            self.loaded.len(),
            self.ignored.len()
        )?;
        for t in &self.loaded {
            write!(f, "  {} <- {} {:?}", t.target, t.source, t.shape)?;
            if t.repeated > 1 {
                write!(f, " (RGB kernel x{} / {})", t.repeated, t.repeated)?;
            }
            writeln!(f)?;
        }
        if !self.ignored.is_empty() {
            writeln!(f, "  ignored: {}", self.ignored.join(", "))?;
        }
        Ok(())
    }
}

/// torchvision name of an encoder tensor path: batch norm `gamma`/`beta` → `weight`/`bias`.
pub fn torchvision_name(target: &str) -> String {
    if let Some(prefix) = target.strip_suffix(".gamma") {
        format!("{prefix}.weight")
    } else if let Some(prefix) = target.strip_suffix(".beta") {
        format!("{prefix}.bias")
    } else {
        target.to_string()
    }
}

/// Reads every tensor of a weight file, as name → data.
fn read_all(path: &Path) -> Result<BTreeMap<String, TensorData>, PretrainedError> {
    let read_err = |message: String| PretrainedError::Read {
        file: path.to_path_buf(),
        message,
    };
    if !path.is_file() {
        return Err(read_err("no such file".to_string()));
    }
    let tensors = match WeightFormat::from_path(path)? {
        WeightFormat::Pytorch => {
            let mut store = PytorchStore::from_file(path);
            store
                .get_all_tensors()
                .map_err(|e| read_err(e.to_string()))?
                .clone()
        }
        WeightFormat::Safetensors => {
            let mut store = SafetensorsStore::from_file(path);
            store
                .get_all_tensors()
                .map_err(|e| read_err(e.to_string()))?
                .clone()
        }
    };
    tensors
        .into_iter()
        .map(|(name, tensor)| {
            let data = bridge::into_data(tensor).map_err(|e| PretrainedError::Data {
                file: path.to_path_buf(),
                tensor: name.clone(),
                message: e.to_string(),
            })?;
            Ok((name, data))
        })
        .collect()
}

/// Converts `data` to f32 values (from f16/bf16/f32/f64).
fn to_f32(data: TensorData, file: &Path, tensor: &str) -> Result<Vec<f32>, PretrainedError> {
    data.try_into_vec_as::<f32>()
        .map_err(|e| PretrainedError::Data {
            file: file.to_path_buf(),
            tensor: tensor.to_string(),
            message: format!("cannot read as 32-bit floats: {e:?}"),
        })
}

/// Repeats a conv kernel `[out, 3, kh, kw]` `k` times along its input channels and divides
/// by `k` (Monodepth2's multi-image conv1): result `[out, 3k, kh, kw]`.
fn repeat_input_channels(values: &[f32], shape: &[usize], k: usize) -> Vec<f32> {
    let [out, cin, kh, kw] = [shape[0], shape[1], shape[2], shape[3]];
    let per_out = cin * kh * kw;
    let scale = 1.0 / k as f32;
    let mut result = Vec::with_capacity(values.len() * k);
    for o in 0..out {
        let kernel = &values[o * per_out..(o + 1) * per_out];
        for _ in 0..k {
            result.extend(kernel.iter().map(|v| v * scale));
        }
    }
    result
}

/// Loads torchvision ResNet weights from `path` into `encoder`.
///
/// Works for any encoder built by [`crate::resnet::ResnetEncoderConfig`] whose depth and
/// width match the file (ResNet-18 or -50 at base width 64 for real ImageNet weights; any
/// width for a file written with matching shapes), with `3k` input channels and 1–4 layers.
///
/// # Errors
/// [`PretrainedError`] naming the file and, where it applies, the tensor. Names, shapes and
/// data are all checked before anything is written, so on those errors the encoder is
/// unchanged; only a failure inside burn-store's final apply ([`PretrainedError::Apply`])
/// could leave it partly written.
pub fn load_resnet_weights(
    encoder: &mut ResnetEncoder,
    path: &Path,
) -> Result<LoadReport, PretrainedError> {
    let mut source = read_all(path)?;
    let targets = encoder.collect(None, None, false);
    let mut prepared = Vec::with_capacity(targets.len());
    let mut loaded = Vec::with_capacity(targets.len());

    for target in &targets {
        let target_name = target.name.clone();
        let expected: Vec<usize> = target.shape.iter().copied().collect();
        let source_name = torchvision_name(&target_name);
        let data = source
            .remove(&source_name)
            .ok_or_else(|| PretrainedError::Missing {
                file: path.to_path_buf(),
                tensor: source_name.clone(),
                target: target_name.clone(),
            })?;
        let found: Vec<usize> = data.shape().iter().copied().collect();
        let wrong_shape = || PretrainedError::WrongShape {
            file: path.to_path_buf(),
            tensor: source_name.clone(),
            target: target_name.clone(),
            expected: expected.clone(),
            found: found.clone(),
        };
        let values = to_f32(data, path, &source_name)?;
        let (values, repeated) = if found == expected {
            (values, 1)
        } else if target_name == "conv1.weight"
            && found.len() == 4
            && expected.len() == 4
            && found[1] == 3
            && expected[1].is_multiple_of(3)
            && [found[0], found[2], found[3]] == [expected[0], expected[2], expected[3]]
        {
            let k = expected[1] / 3;
            (repeat_input_channels(&values, &found, k), k)
        } else {
            return Err(wrong_shape());
        };
        let mut data = TensorData::new(values, expected.clone());
        if target.dtype != DType::F32 {
            data = data
                .try_cast(target.dtype)
                .map_err(|e| PretrainedError::Data {
                    file: path.to_path_buf(),
                    tensor: source_name.clone(),
                    message: format!("cannot convert to {:?}: {e:?}", target.dtype),
                })?;
        }
        prepared.push(bridge::from_data(data, target_name.clone(), None));
        loaded.push(LoadedTensor {
            source: source_name,
            target: target_name,
            shape: expected,
            repeated,
        });
    }

    let result = encoder.apply(prepared, None, None, false);
    if !result.errors.is_empty() || !result.missing.is_empty() {
        return Err(PretrainedError::Apply {
            file: path.to_path_buf(),
            message: result.to_string(),
        });
    }
    Ok(LoadReport {
        file: path.to_path_buf(),
        loaded,
        ignored: source.into_keys().collect(),
    })
}
