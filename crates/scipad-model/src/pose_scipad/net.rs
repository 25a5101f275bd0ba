//! The SCIPaD PoseNet: semantic branch + frozen feature branch -> CAFFE -> PCA -> HPEI ->
//! decoder, with every Table V ablation and the released code's deviations as switches.
//!
//! # Which frame is which
//! For each source frame `s` in {-1, +1} of a training snippet:
//! - the CAFFE **query** (the paper's target `I^t`) is frame 0, whose depth gives the point
//!   cloud, and the **reference** `I^r` is frame `s`;
//! - the semantic branch sees the pair concatenated along channels in **temporal order**
//!   (`[frame -1, frame 0]` for `s = -1`, `[frame 0, frame +1]` for `s = +1`), as Monodepth2;
//! - the predicted transform is to be **inverted for `s = -1`** ([`ScipadPoseOutput::invert`],
//!   Monodepth2's `transformation_from_parameters(.., invert=True)`), so that the caller always
//!   obtains the motion from frame 0 to frame `s`.
//!
//! The released code instead makes frame -1 the query of the backward pair (its point cloud
//! input is zeros there anyway); `released_backward_query` reproduces that. The point cloud is
//! still frame 0's, the only depth the forward receives.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::pose_decoder::PoseOutput;
use crate::resnet::{check_input_size, ModelSize, ResnetDepth, ResnetEncoder, ResnetEncoderConfig};

use super::caffe::{caffe_with, CaffeOptions, FeatureFlow};
use super::decoder::ScipadPoseDecoder;
use super::error::ScipadPoseError;
use super::frozen::{FrozenFeatureBranch, FrozenMode};
use super::hpei::{Hpei, HpeiMode};
use super::pca::{Pca, PcaConfig};
use super::points::point_cloud_pyramid;

/// Image sizes must be multiples of this (ResNet-18's H/32 stage; the HPEI's x0.5 steps then
/// always halve even sizes).
pub const SIZE_MULTIPLE: usize = 32;

/// Configuration of the [`ScipadPoseNet`]. Defaults are the paper's design; every Table V
/// ablation and every behaviour of the released code we deviate from is a switch.
#[derive(Config, Debug)]
pub struct ScipadPoseNetConfig {
    /// `Full` (paper) or `Tiny` (same architecture, every width / 4: ResNet base width 16,
    /// embedding 24, decoder 64 -> 16).
    #[config(default = "ModelSize::Full")]
    pub size: ModelSize,
    /// CAFFE windows at H/4, H/8, H/16.
    #[config(default = "[9, 5, 3]")]
    pub windows: [usize; 3],
    /// CAFFE softmax temperature (1 in the paper).
    #[config(default = 1.0)]
    pub temperature: f64,

    /// Table V "unfrozen backbone": the feature-flow ResNet-50 is trained.
    #[config(default = false)]
    pub unfrozen_flow_backbone: bool,
    /// Table V "w/o confidence reweighting": `F_p = f(S_r) + f(S_a) + g(P)`.
    #[config(default = false)]
    pub without_confidence: bool,
    /// Table V "w/o feature normalization": CAFFE on raw features (dot products).
    #[config(default = false)]
    pub without_feature_normalization: bool,
    /// Table V "w/o feature flow": no `f(S_r)` term.
    #[config(default = false)]
    pub without_feature_flow: bool,
    /// Table V "w/o absolute feature position": no `f(S_a)` term.
    #[config(default = false)]
    pub without_absolute_position: bool,
    /// Table V "w/o depth predictions": no `g(P)` term (depth and intrinsics are then unused).
    #[config(default = false)]
    pub without_depth_points: bool,
    /// Table V "w/ shared embedding layer": one 3-input embedding for all clues, the
    /// 2-channel ones zero-padded.
    #[config(default = false)]
    pub shared_embedding: bool,
    /// Table V "w/o gating mechanism": HPEI sums `reduce(F_p) + F_s` without gates.
    #[config(default = false)]
    pub without_gating: bool,
    /// Table V "decode F_s only": the decoder sees the semantic H/32 features only; the frozen
    /// branch, CAFFE, PCA and HPEI are not built.
    #[config(default = false)]
    pub decode_semantic_only: bool,
    /// Table V "decode F_p only": HPEI without semantic features (no gate), the semantic
    /// branch is not built.
    #[config(default = false)]
    pub decode_positional_only: bool,

    /// Released code: the frozen branch's BatchNorm stays in training mode.
    #[config(default = false)]
    pub released_frozen_batchnorm_training: bool,
    /// Released code: each frozen stage's last block has no ReLUs (see `frozen`).
    #[config(default = false)]
    pub released_strip_last_block_relus: bool,
    /// Released code: flow and points min-max normalised over the whole batch.
    #[config(default = false)]
    pub released_batch_min_max: bool,
    /// Released code: the point cloud is zeros (its caller never passed one).
    #[config(default = false)]
    pub released_zero_points: bool,
    /// Released code: frame -1 is the CAFFE query of the backward pair.
    #[config(default = false)]
    pub released_backward_query: bool,
    /// Detach the depth before building the point cloud (no PoseNet gradient into DepthNet).
    #[config(default = true)]
    pub detach_points: bool,
}

/// The rows of the paper's Table V, each one switch of [`ScipadPoseNetConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TableVAblation {
    /// CAFFE: unfrozen backbone.
    UnfrozenBackbone,
    /// CAFFE: w/o confidence reweighting.
    WithoutConfidence,
    /// CAFFE: w/o feature normalization.
    WithoutFeatureNormalization,
    /// PCA: w/o feature flow.
    WithoutFeatureFlow,
    /// PCA: w/o absolute feature position.
    WithoutAbsolutePosition,
    /// PCA: w/o depth predictions.
    WithoutDepthPoints,
    /// PCA: w/ shared embedding layer.
    SharedEmbedding,
    /// HPEI: w/o gating mechanism.
    WithoutGating,
    /// HPEI: decode F_s only.
    DecodeSemanticOnly,
    /// HPEI: decode F_p only.
    DecodePositionalOnly,
}

impl TableVAblation {
    /// Every row, in the paper's order.
    pub const ALL: [TableVAblation; 10] = [
        TableVAblation::UnfrozenBackbone,
        TableVAblation::WithoutConfidence,
        TableVAblation::WithoutFeatureNormalization,
        TableVAblation::WithoutFeatureFlow,
        TableVAblation::WithoutAbsolutePosition,
        TableVAblation::WithoutDepthPoints,
        TableVAblation::SharedEmbedding,
        TableVAblation::WithoutGating,
        TableVAblation::DecodeSemanticOnly,
        TableVAblation::DecodePositionalOnly,
    ];

    /// A short kebab-case name, e.g. for a CLI flag or a results table.
    pub fn name(self) -> &'static str {
        match self {
            TableVAblation::UnfrozenBackbone => "unfrozen-backbone",
            TableVAblation::WithoutConfidence => "without-confidence",
            TableVAblation::WithoutFeatureNormalization => "without-feature-normalization",
            TableVAblation::WithoutFeatureFlow => "without-feature-flow",
            TableVAblation::WithoutAbsolutePosition => "without-absolute-position",
            TableVAblation::WithoutDepthPoints => "without-depth-points",
            TableVAblation::SharedEmbedding => "shared-embedding",
            TableVAblation::WithoutGating => "without-gating",
            TableVAblation::DecodeSemanticOnly => "decode-semantic-only",
            TableVAblation::DecodePositionalOnly => "decode-positional-only",
        }
    }

    /// Parses [`Self::name`].
    ///
    /// # Errors
    /// An unknown name, listing the known ones.
    pub fn parse(name: &str) -> Result<Self, ScipadPoseError> {
        Self::ALL
            .into_iter()
            .find(|a| a.name() == name)
            .ok_or_else(|| {
                let known: Vec<&str> = Self::ALL.iter().map(|a| a.name()).collect();
                ScipadPoseError::BadConfig(format!(
                    "unknown Table V ablation `{name}`; known: {}",
                    known.join(", ")
                ))
            })
    }

    /// `config` with this ablation's switch turned on.
    pub fn apply(self, config: ScipadPoseNetConfig) -> ScipadPoseNetConfig {
        match self {
            TableVAblation::UnfrozenBackbone => config.with_unfrozen_flow_backbone(true),
            TableVAblation::WithoutConfidence => config.with_without_confidence(true),
            TableVAblation::WithoutFeatureNormalization => {
                config.with_without_feature_normalization(true)
            }
            TableVAblation::WithoutFeatureFlow => config.with_without_feature_flow(true),
            TableVAblation::WithoutAbsolutePosition => config.with_without_absolute_position(true),
            TableVAblation::WithoutDepthPoints => config.with_without_depth_points(true),
            TableVAblation::SharedEmbedding => config.with_shared_embedding(true),
            TableVAblation::WithoutGating => config.with_without_gating(true),
            TableVAblation::DecodeSemanticOnly => config.with_decode_semantic_only(true),
            TableVAblation::DecodePositionalOnly => config.with_decode_positional_only(true),
        }
    }
}

/// Which neighbour of frame 0 the pair holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SourceFrame {
    /// Frame -1 (precedes frame 0): the transform is inverted.
    Previous,
    /// Frame +1.
    Next,
}

/// The inputs of one PoseNet pass.
#[derive(Debug, Clone)]
pub struct ScipadPoseInput {
    /// Frame 0 `[B, 3, H, W]`, values in [0, 1].
    pub frame0: Tensor<4>,
    /// Frame `s` `[B, 3, H, W]`, values in [0, 1].
    pub source: Tensor<4>,
    /// Which neighbour `source` is.
    pub source_frame: SourceFrame,
    /// DepthNet's depth of frame 0 `[B, 1, H, W]` (metres, or the depth network's units).
    pub depth0: Tensor<4>,
    /// Inverse intrinsics for `H x W` images, `[B, 4, 4]`.
    pub inv_k: Tensor<3>,
}

/// Frame 0's frozen-branch features at H/4, H/8, H/16 ([`ScipadPoseNet::frame0_features`]).
#[derive(Debug, Clone)]
pub struct Frame0Features([Tensor<4>; 3]);

/// The pose of one pair.
#[derive(Debug, Clone)]
pub struct ScipadPoseOutput {
    /// Axis-angle and translation `[B, 1, 3]` each, as predicted for the pair in temporal
    /// order.
    pub pose: PoseOutput,
    /// Whether the caller must invert the transform built from `pose` to get frame 0 -> `s`
    /// (true for [`SourceFrame::Previous`], as Monodepth2).
    pub invert: bool,
}

/// Every intermediate of a pass, for tests and diagnostics.
#[derive(Debug, Clone)]
pub struct ScipadPoseDetails {
    /// Semantic features `F_s` at H/4..H/32 (absent for "decode F_p only").
    pub semantic: Option<[Tensor<4>; 4]>,
    /// CAFFE flow and confidence at H/4, H/8, H/16 (absent for "decode F_s only").
    pub flows: Option<[FeatureFlow; 3]>,
    /// Point cloud at H/4, H/8, H/16 (absent when not used).
    pub points: Option<[Tensor<4>; 3]>,
    /// Positional embeddings `F_p` (absent for "decode F_s only").
    pub positional: Option<[Tensor<4>; 3]>,
    /// The H/32 features the decoder sees.
    pub fused: Tensor<4>,
    /// The pose.
    pub output: ScipadPoseOutput,
}

/// Settings of a built network that are not parameters.
#[derive(Debug, Clone)]
struct Settings {
    windows: [usize; 3],
    caffe: CaffeOptions,
    use_points: bool,
    zero_points: bool,
    detach_points: bool,
    backward_query: bool,
}

/// The SCIPaD PoseNet.
#[derive(Module, Debug)]
pub struct ScipadPoseNet {
    /// ResNet-18 on the 6-channel pair (absent for "decode F_p only").
    pub semantic: Option<ResnetEncoder>,
    /// The feature-flow ResNet-50 (absent for "decode F_s only").
    pub frozen: Option<FrozenFeatureBranch>,
    /// Positional clue aggregator (absent for "decode F_s only").
    pub pca: Option<Pca>,
    /// Hierarchical positional embedding injector (absent for "decode F_s only").
    pub hpei: Option<Hpei>,
    /// Pose decoder.
    pub decoder: ScipadPoseDecoder,
    #[module(skip)]
    settings: Settings,
}

impl ScipadPoseNetConfig {
    /// The paper's network at the tiny size (every width / 4).
    pub fn tiny() -> Self {
        Self::new().with_size(ModelSize::Tiny)
    }

    /// Semantic branch: ResNet-18, 6 input channels (the pair).
    pub fn semantic_encoder_config(&self) -> ResnetEncoderConfig {
        ResnetEncoderConfig::preset(ResnetDepth::Resnet18, self.size, 6)
    }

    /// Feature-flow branch: ResNet-50 up to layer3, 3 input channels (one frame).
    pub fn frozen_encoder_config(&self) -> ResnetEncoderConfig {
        ResnetEncoderConfig::preset(ResnetDepth::Resnet50, self.size, 3).with_num_layers(3)
    }

    /// PCA embedding width: 96 at full size.
    pub fn embed_dim(&self) -> usize {
        96 / self.size.width_divisor()
    }

    /// Checks the combination of switches.
    ///
    /// # Errors
    /// Windows that are not odd, a bad temperature, both "decode only" ablations, or a PCA
    /// left with no clue.
    pub fn validate(&self) -> Result<(), ScipadPoseError> {
        for &window in &self.windows {
            if window == 0 || window % 2 == 0 {
                return Err(ScipadPoseError::BadWindow { window });
            }
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(ScipadPoseError::BadTemperature {
                temperature: self.temperature,
            });
        }
        if self.decode_semantic_only && self.decode_positional_only {
            return Err(ScipadPoseError::BadConfig(
                "decode_semantic_only and decode_positional_only exclude each other".into(),
            ));
        }
        if self.unfrozen_flow_backbone && self.released_frozen_batchnorm_training {
            return Err(ScipadPoseError::BadConfig(
                "unfrozen_flow_backbone and released_frozen_batchnorm_training exclude each other"
                    .into(),
            ));
        }
        if self.without_gating && self.decode_positional_only {
            return Err(ScipadPoseError::BadConfig(
                "without_gating has no effect with decode_positional_only (there is no gate)"
                    .into(),
            ));
        }
        Ok(())
    }

    fn pca_config(&self) -> PcaConfig {
        PcaConfig::new()
            .with_embed_dim(self.embed_dim())
            .with_use_flow(!self.without_feature_flow)
            .with_use_position(!self.without_absolute_position)
            .with_use_points(!self.without_depth_points)
            .with_use_confidence(!self.without_confidence)
            .with_shared_embedding(self.shared_embedding)
            .with_batch_min_max(self.released_batch_min_max)
    }

    /// Builds the network on `device`.
    ///
    /// # Errors
    /// See [`Self::validate`].
    pub fn init(&self, device: &Device) -> Result<ScipadPoseNet, ScipadPoseError> {
        self.validate()?;
        let semantic_config = self.semantic_encoder_config();
        let stage = semantic_config.stage_channels(); // [stem, c1, c2, c3, c4]
        let semantic_channels = [stage[1], stage[2], stage[3], stage[4]];
        let div = self.size.width_divisor();

        let semantic = (!self.decode_positional_only).then(|| semantic_config.init(device));
        let positional = !self.decode_semantic_only;
        let frozen = if positional {
            let mode = if self.unfrozen_flow_backbone {
                FrozenMode::Trainable
            } else if self.released_frozen_batchnorm_training {
                FrozenMode::ReleasedTrainingBatchNorm
            } else {
                FrozenMode::Frozen
            };
            Some(FrozenFeatureBranch::new(
                self.frozen_encoder_config().init(device),
                mode,
                self.released_strip_last_block_relus,
            )?)
        } else {
            None
        };
        let pca = positional
            .then(|| self.pca_config().init(device))
            .transpose()?;
        let hpei = positional.then(|| {
            let mode = if self.decode_positional_only {
                HpeiMode::PositionalOnly
            } else if self.without_gating {
                HpeiMode::Ungated
            } else {
                HpeiMode::Gated
            };
            Hpei::new(semantic_channels, self.embed_dim(), mode, device)
        });
        Ok(ScipadPoseNet {
            semantic,
            frozen,
            pca,
            hpei,
            decoder: ScipadPoseDecoder::new(semantic_channels[3], 256 / div, 64 / div, device),
            settings: Settings {
                windows: self.windows,
                caffe: CaffeOptions {
                    temperature: self.temperature,
                    normalize: !self.without_feature_normalization,
                },
                use_points: !self.without_depth_points,
                zero_points: self.released_zero_points,
                detach_points: self.detach_points,
                backward_query: self.released_backward_query,
            },
        })
    }
}

impl ScipadPoseNet {
    /// CAFFE at one level. Features that carry no graph (the frozen branch) are matched
    /// outside autodiff, which records nothing and saves its bookkeeping on the `d^2` slices;
    /// the result is lifted back as a constant.
    fn level_flow(
        &self,
        query: Tensor<4>,
        reference: Tensor<4>,
        window: usize,
    ) -> Result<FeatureFlow, ScipadPoseError> {
        let options = &self.settings.caffe;
        let Some(strategy) = query.gradient_checkpointing_strategy() else {
            return caffe_with(query, reference, window, options); // not on autodiff
        };
        if query.is_tracked() || reference.is_tracked() {
            return caffe_with(query, reference, window, options);
        }
        let flow = caffe_with(query.inner(), reference.inner(), window, options)?;
        // Same checkpointing strategy as the inputs: burn panics on mixed strategies.
        let lift =
            |t: Tensor<4>| Tensor::from_inner(t).with_gradient_checkpointing_strategy(strategy);
        Ok(FeatureFlow {
            flow: lift(flow.flow),
            confidence: lift(flow.confidence),
        })
    }

    /// The pose of one (frame 0, frame s) pair. See the module docs for the frame roles.
    ///
    /// # Shapes
    /// - `frame0`, `source`: `[B, 3, H, W]`, H and W multiples of 32
    /// - `depth0`: `[B, 1, H, W]`; `inv_k`: `[B, 4, 4]`
    /// - output: axis-angle and translation `[B, 1, 3]`
    ///
    /// # Errors
    /// Images of different shapes, not 3 channels or not multiples of 32; depth or intrinsics
    /// of the wrong shape.
    pub fn forward(&self, input: ScipadPoseInput) -> Result<ScipadPoseOutput, ScipadPoseError> {
        Ok(self.forward_detailed_with(input, None)?.output)
    }

    /// Frame 0's features of the frozen branch (`None` without the branch). A step has a pair
    /// per source and frame 0 is in each: computing them once and passing them to
    /// [`Self::forward_with`] saves one ResNet-50 pass per extra source (of four per
    /// 3-frame snippet), with the same result.
    ///
    /// # Errors
    /// An image the encoder cannot take.
    pub fn frame0_features(
        &self,
        frame0: Tensor<4>,
    ) -> Result<Option<Frame0Features>, ScipadPoseError> {
        match &self.frozen {
            Some(frozen) => Ok(Some(Frame0Features(frozen.forward(frame0)?))),
            None => Ok(None),
        }
    }

    /// [`Self::forward`] with frame 0's frozen features from [`Self::frame0_features`] (of
    /// the same `frame0`).
    ///
    /// # Errors
    /// As [`Self::forward`].
    pub fn forward_with(
        &self,
        input: ScipadPoseInput,
        frame0_features: Option<&Frame0Features>,
    ) -> Result<ScipadPoseOutput, ScipadPoseError> {
        Ok(self.forward_detailed_with(input, frame0_features)?.output)
    }

    /// [`Self::forward`], also returning every intermediate.
    ///
    /// # Errors
    /// As [`Self::forward`].
    pub fn forward_detailed(
        &self,
        input: ScipadPoseInput,
    ) -> Result<ScipadPoseDetails, ScipadPoseError> {
        self.forward_detailed_with(input, None)
    }

    fn forward_detailed_with(
        &self,
        input: ScipadPoseInput,
        frame0_features: Option<&Frame0Features>,
    ) -> Result<ScipadPoseDetails, ScipadPoseError> {
        let ScipadPoseInput {
            frame0,
            source,
            source_frame,
            depth0,
            inv_k,
        } = input;
        let [b, c, h, w] = frame0.dims();
        if source.dims() != frame0.dims() {
            return Err(ScipadPoseError::ShapeMismatch {
                left: "frame0",
                left_shape: frame0.dims().to_vec(),
                right: "source",
                right_shape: source.dims().to_vec(),
            });
        }
        if c != 3 {
            return Err(ScipadPoseError::BadShape {
                name: "frame0",
                shape: frame0.dims().to_vec(),
                expected: "[B, 3, H, W]".into(),
            });
        }
        check_input_size("ScipadPoseNet", h, w, SIZE_MULTIPLE)?;
        let points_used =
            self.frozen.is_some() && self.settings.use_points && !self.settings.zero_points;
        if points_used && depth0.dims() != [b, 1, h, w] {
            return Err(ScipadPoseError::BadShape {
                name: "depth0",
                shape: depth0.dims().to_vec(),
                expected: format!("[{b}, 1, {h}, {w}] (frame0's batch and size)"),
            });
        }
        let previous = source_frame == SourceFrame::Previous;

        // Semantic branch on the pair in temporal order.
        let semantic = match &self.semantic {
            Some(encoder) => {
                let pair = if previous {
                    Tensor::cat(vec![source.clone(), frame0.clone()], 1) // [B, 6, H, W]
                } else {
                    Tensor::cat(vec![frame0.clone(), source.clone()], 1) // [B, 6, H, W]
                };
                let mut stages = encoder.forward(pair)?.into_iter().skip(1); // layer1..layer4
                let mut next = || stages.next().expect("ResNet-18 has four layers");
                Some([next(), next(), next(), next()])
            }
            None => None,
        };

        // Positional branch: frozen features -> CAFFE -> point cloud -> PCA.
        let sizes = [[h / 4, w / 4], [h / 8, w / 8], [h / 16, w / 16]];
        let (flows, points, positional) = match (&self.frozen, &self.pca) {
            (Some(frozen), Some(pca)) => {
                let f0 = match frame0_features {
                    Some(Frame0Features(f)) => {
                        if f[0].dims()[0] != b {
                            return Err(ScipadPoseError::BadShape {
                                name: "frame0_features",
                                shape: f[0].dims().to_vec(),
                                expected: format!("frame 0's features for a batch of {b}"),
                            });
                        }
                        f.clone()
                    }
                    None => frozen.forward(frame0)?,
                };
                let fs = frozen.forward(source)?;
                let (fq, fr) = if previous && self.settings.backward_query {
                    (fs, f0)
                } else {
                    (f0, fs)
                };
                let points = if !self.settings.use_points {
                    None
                } else if self.settings.zero_points {
                    let device = depth0.device();
                    Some(sizes.map(|[sh, sw]| Tensor::<4>::zeros([b, 3, sh, sw], &device)))
                } else {
                    Some(point_cloud_pyramid(
                        depth0,
                        inv_k,
                        sizes,
                        self.settings.detach_points,
                    )?)
                };
                let mut flows = Vec::with_capacity(3);
                let mut positional = Vec::with_capacity(3);
                for (i, (q, r)) in fq.into_iter().zip(fr).enumerate() {
                    let flow = self.level_flow(q, r, self.settings.windows[i])?;
                    let level_points = match &points {
                        Some(p) => p[i].clone(),
                        // Unused by a PCA without the point term; zeros keep one signature.
                        None => {
                            Tensor::zeros([b, 3, sizes[i][0], sizes[i][1]], &flow.flow.device())
                        }
                    };
                    positional.push(pca.forward(
                        flow.flow.clone(),
                        flow.confidence.clone(),
                        level_points,
                    )); // [B, E, h_i, w_i]
                    flows.push(flow);
                }
                let flows: [FeatureFlow; 3] = flows.try_into().expect("three levels");
                let positional: [Tensor<4>; 3] = positional.try_into().expect("three levels");
                (Some(flows), points, Some(positional))
            }
            _ => (None, None, None),
        };

        let fused = match (&self.hpei, &positional, &semantic) {
            (Some(hpei), Some(p), s) => hpei.forward(s.clone(), p.clone()), // [B, c4, H/32, W/32]
            (_, _, Some(s)) => s[3].clone(),                                // decode F_s only
            _ => unreachable!("ScipadPoseNetConfig::validate keeps one branch"),
        };
        let pose = self.decoder.forward(fused.clone());
        Ok(ScipadPoseDetails {
            semantic,
            flows,
            points,
            positional,
            fused,
            output: ScipadPoseOutput {
                pose,
                invert: previous,
            },
        })
    }
}
