//! Mixed precision: convolutions in bf16/f16, everything else in float32.
//!
//! The convolutions are nearly all of a training step's arithmetic, and the part that runs
//! on tensor cores in a 16-bit type. So, like PyTorch's autocast, a scope switches every
//! convolution of the networks to a 16-bit compute type: the float32 weights are cast on
//! the way in (the cast is differentiable, so the gradients land on the float32 master
//! weights), the input too, and the output is cast back to float32. BatchNorm, the
//! activations, the objective (SSIM, L1, smoothness), the geometry and Adam's state stay
//! float32.
//!
//! The scope is per thread (the step's forward runs on the thread that calls it), so tests
//! running in parallel threads do not see each other's setting.

use std::cell::Cell;

use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::module::conv2d as conv2d_op;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{FloatDType, Tensor};
use serde::{Deserialize, Serialize};

/// The compute type of the convolutions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Everything in float32.
    #[default]
    F32,
    /// Convolutions in bfloat16 (float32's range, 8 bits of mantissa).
    Bf16,
    /// Convolutions in float16 (no loss scaling: prefer bf16).
    F16,
}

impl Precision {
    /// The 16-bit type, or `None` for float32.
    pub fn conv_dtype(self) -> Option<FloatDType> {
        match self {
            Precision::F32 => None,
            Precision::Bf16 => Some(FloatDType::BF16),
            Precision::F16 => Some(FloatDType::F16),
        }
    }
}

thread_local! {
    static CONV_PRECISION: Cell<Precision> = const { Cell::new(Precision::F32) };
}

/// Restores the previous precision when dropped.
#[must_use = "the precision reverts when the guard is dropped"]
pub struct PrecisionScope {
    previous: Precision,
}

impl Drop for PrecisionScope {
    fn drop(&mut self) {
        CONV_PRECISION.with(|p| p.set(self.previous));
    }
}

/// Runs this thread's convolutions at `precision` until the guard is dropped.
pub fn scope(precision: Precision) -> PrecisionScope {
    PrecisionScope {
        previous: CONV_PRECISION.with(|p| p.replace(precision)),
    }
}

/// This thread's convolution precision.
pub fn current() -> Precision {
    CONV_PRECISION.with(Cell::get)
}

/// `conv.forward(x)` at this thread's precision; float32 in, float32 out.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(dtype) = current().conv_dtype() else {
        return conv.forward(x);
    };
    let ((top, bottom), (left, right)) = match conv.padding {
        PaddingConfig2d::Valid => ((0, 0), (0, 0)),
        PaddingConfig2d::Explicit(top, left, bottom, right) => ((top, bottom), (left, right)),
        // None of the networks uses `Same`; burn keeps its arithmetic private.
        PaddingConfig2d::Same => return conv.forward(x),
    };
    let options = ConvOptions::new_with_padding(
        conv.stride,
        [(top, bottom), (left, right)],
        conv.dilation,
        conv.groups,
    );
    conv2d_op(
        x.cast(dtype),
        conv.weight.val().cast(dtype),
        conv.bias.as_ref().map(|b| b.val().cast(dtype)),
        options,
    )
    .cast(FloatDType::F32)
}
