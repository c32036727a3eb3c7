//! The model plan: MODEL.md's decoder described once, from a
//! [`ModelConfig`].
//!
//! Each step of the plan is one declaration of its part of the model: its
//! tensor list (`tensors`), its typed weights and how it takes them from a
//! checked checkpoint (`load`) and checks weights built in code (`check`),
//! its arithmetic work and traffic (`cost`, a [`Cost`]) and the traced
//! stage it ends (`STAGE`, a [`StageId`]). Everything that needs the
//! model's structure reads the steps: the checkpoint layout
//! ([`crate::layout::expected_tensors`]), the loader
//! ([`crate::weights::ModelWeights::from_checkpoint`]), random
//! initialisation, the derived sizes and limits of
//! [`ModelConfig::validate`], `bench`'s FLOP split ([`ModelPlan::cost`])
//! and both executors (the CPU decoder walks [`ModelPlan`] and records
//! its stages by id; the GPU planner turns it into launches).
//!
//! - [`BackbonePlan`]: the ResNet-18 walk for a frame size, every
//!   convolution ([`ConvStep`]) with its channels, window and input and
//!   output maps, the max-pool and the residual/downsample structure
//!   ([`BlockStep`]); weights [`ResNet18`], [`BasicBlock`].
//! - [`Dims`]: every scalar size (feature grid, sequence lengths, widths),
//!   computed with checked arithmetic.
//! - [`TokenPlan`] (weights [`TokenParams`]), [`EncoderStep`]
//!   ([`EncoderBlock`]), [`DecoderStep`] ([`DecoderBlock`]), both around a
//!   [`MambaStep`] ([`MambaParams`]), and [`HeadPlan`] ([`HeadParams`]):
//!   token assembly, the Mamba blocks and the head.
//! - [`StagePlan`]: the traced stage boundaries (`features` … `actions`).
//! - [`BufferPlan`]: the buffer sizes a step needs.
//!
//! [`window_out_size`] is the one function that computes a convolution's or
//! a pooling window's output size.

use crate::checkpoint::DType;
use crate::config::ModelConfig;
use crate::error::{ConfigError, LoadError, WeightsMismatch};
use crate::layout::Part;
use crate::weights::{ConvBn, Param, Tensors, check_held, fold_batch_norm, held, held_bias};

/// Output channels of ResNet-18's four stages.
pub const STAGE_CHANNELS: [usize; 4] = [64, 128, 256, 512];
/// BasicBlocks per ResNet-18 stage.
pub const BLOCKS_PER_STAGE: usize = 2;
/// Channels of the RGB frame the stem reads.
pub const FRAME_CHANNELS: usize = 3;
/// Output channels of the stem (and of the max-pool).
pub const STEM_CHANNELS: usize = 64;
/// Width of the backbone's output features (layer4's channels).
pub const FEATURE_CHANNELS: usize = STAGE_CHANNELS[STAGE_CHANNELS.len() - 1];
/// The four BatchNorm parameter suffixes, in checkpoint order.
pub const BN_PARTS: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// The stem convolution's window: 7×7, stride 2, padding 3.
pub const STEM_WINDOW: Window = Window::new(7, 2, 3);
/// The stem max-pool's window: 3×3, stride 2, padding 1.
pub const POOL_WINDOW: Window = Window::new(3, 2, 1);
/// The shortcut convolution's window: 1×1, stride 2, no padding.
pub const DOWNSAMPLE_WINDOW: Window = Window::new(1, 2, 0);

/// The traced stage names, in pipeline order (the fixtures' names).
pub const STAGE_NAMES: [&str; 6] = [
    "features",
    "tokens",
    "encoded",
    "action_tokens",
    "actions_norm",
    "actions",
];

/// A traced stage boundary, the id each plan step declares for the stage
/// it ends (its name is the fixtures' name, [`STAGE_NAMES`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StageId {
    /// The backbone's features, `[Hf, Wf, 512]`.
    Features,
    /// The assembled tokens, `[L1, d]`.
    Tokens,
    /// The encoder's output, `[L1, d]`.
    Encoded,
    /// The decoder's action tokens, `[k, d]`.
    ActionTokens,
    /// The head's normalised actions, `[k, J]`.
    ActionsNorm,
    /// The actions, `[k, J]`.
    Actions,
}

impl StageId {
    /// Every stage, in pipeline order.
    pub const ALL: [StageId; 6] = [
        StageId::Features,
        StageId::Tokens,
        StageId::Encoded,
        StageId::ActionTokens,
        StageId::ActionsNorm,
        StageId::Actions,
    ];

    /// The fixtures' name of the stage.
    pub fn name(self) -> &'static str {
        STAGE_NAMES[self as usize]
    }
}

/// The arithmetic work and minimum memory traffic of a plan step: two FLOP
/// per multiply-add of its convolutions, linear layers, causal conv1d and
/// scan (element-wise work such as LayerNorm and activations is not
/// counted), and four bytes for each parameter, input and output value,
/// each moved once.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Cost {
    /// Floating-point operations.
    pub flops: f64,
    /// Bytes read and written at the least.
    pub bytes: f64,
}

impl Cost {
    /// The cost of `macs` multiply-adds over `values` f32 values moved.
    fn new(macs: usize, values: usize) -> Self {
        Self {
            flops: 2.0 * macs as f64,
            bytes: 4.0 * values as f64,
        }
    }
}

impl std::ops::Add for Cost {
    type Output = Cost;
    fn add(self, o: Cost) -> Cost {
        Cost {
            flops: self.flops + o.flops,
            bytes: self.bytes + o.bytes,
        }
    }
}

impl std::iter::Sum for Cost {
    fn sum<I: Iterator<Item = Cost>>(iter: I) -> Cost {
        iter.fold(Cost::default(), |a, b| a + b)
    }
}

/// A bias-free linear layer's weight as held, or the error naming `spec`
/// (the weight's) when the layer holds a bias the plan does not have.
fn unbiased<'a>(
    spec: &TensorSpec,
    weight: &'a Param,
    bias: &Option<Param>,
) -> Result<crate::weights::Held<'a>, WeightsMismatch> {
    match bias {
        None => Ok(held(weight)),
        Some(b) => Err(WeightsMismatch {
            tensor: spec.name.clone(),
            expected: "no bias".into(),
            actual: format!("a bias of shape {:?}", b.shape),
        }),
    }
}

/// Values of every tensor in `specs` (saturating; exact in a plan).
fn values(specs: &[TensorSpec]) -> usize {
    specs.iter().fold(0usize, |s, t| {
        s.saturating_add(t.checked_len().unwrap_or(usize::MAX))
    })
}

/// Output size along one axis of a convolution or pooling window,
/// `floor((n + 2·pad - kernel) / stride) + 1`: the one place it is
/// computed. `None` where the padded input is smaller than the kernel, the
/// stride is 0 or the result does not fit in `usize` (the sum is formed in
/// 128 bits, so a huge `n` never wraps).
pub fn window_out_size(n: usize, kernel: usize, stride: usize, pad: usize) -> Option<usize> {
    if stride == 0 {
        return None;
    }
    let padded = n as u128 + 2 * pad as u128;
    let span = padded.checked_sub(kernel as u128)?;
    usize::try_from(span / stride as u128 + 1).ok()
}

/// A square sliding window (convolution or pooling), the same on both axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Window {
    /// Kernel side.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Zero (or, for the max-pool, -∞) padding on each side.
    pub pad: usize,
}

impl Window {
    /// A `kernel×kernel` window with `stride` and `pad`.
    pub const fn new(kernel: usize, stride: usize, pad: usize) -> Self {
        Self {
            kernel,
            stride,
            pad,
        }
    }

    /// The 3×3, padding-1 window of a BasicBlock's convolutions.
    pub const fn conv3x3(stride: usize) -> Self {
        Self::new(3, stride, 1)
    }

    /// Output size along one axis ([`window_out_size`]).
    pub fn out(self, n: usize) -> Option<usize> {
        window_out_size(n, self.kernel, self.stride, self.pad)
    }

    /// Output `(rows, columns)` for an `h×w` input.
    pub fn out_hw(self, h: usize, w: usize) -> Option<(usize, usize)> {
        Some((self.out(h)?, self.out(w)?))
    }
}

/// An HWC feature map's shape: `h` rows, `w` columns, `c` channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MapShape {
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels.
    pub c: usize,
}

impl MapShape {
    /// An `h×w×c` map.
    pub const fn new(h: usize, w: usize, c: usize) -> Self {
        Self { h, w, c }
    }

    /// Values, `h·w·c`; `None` when it overflows.
    pub fn checked_len(&self) -> Option<usize> {
        self.h.checked_mul(self.w)?.checked_mul(self.c)
    }

    /// Values, `h·w·c`, saturating (exact for a plan built by
    /// [`ModelPlan::new`], whose every map was checked).
    pub fn len(&self) -> usize {
        self.checked_len().unwrap_or(usize::MAX)
    }

    /// True for a map with no values.
    pub fn is_empty(&self) -> bool {
        self.h == 0 || self.w == 0 || self.c == 0
    }

    /// `[h, w, c]`, the trace's shape of a map.
    pub fn dims(&self) -> Vec<usize> {
        vec![self.h, self.w, self.c]
    }
}

/// What a tensor of the contract is, so that initialisation and
/// inspection need not parse its name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TensorRole {
    /// A convolution weight `[Cout, Cin, k, k]` of the backbone.
    ConvWeight,
    /// A BatchNorm gain; `residual_branch` for the last BN of a block's
    /// residual branch (`bn2`).
    BnWeight {
        /// True for `bn2`.
        residual_branch: bool,
    },
    /// A BatchNorm bias.
    BnBias,
    /// A BatchNorm running mean.
    BnMean,
    /// A BatchNorm running variance.
    BnVar,
    /// A linear layer's weight `[out, in]` (projections, the head, Mamba's
    /// `in_proj`, `x_proj` and `out_proj`).
    LinearWeight,
    /// A linear layer's bias `[out]`.
    LinearBias,
    /// `pos_embed`.
    PosEmbed,
    /// `action_queries`.
    ActionQueries,
    /// A LayerNorm gain.
    NormWeight,
    /// A LayerNorm bias.
    NormBias,
    /// Mamba's depthwise `conv1d.weight` `[d_inner, 1, K]`.
    Conv1dWeight,
    /// Mamba's `conv1d.bias`.
    Conv1dBias,
    /// Mamba's `dt_proj.weight` `[d_inner, R]`.
    DtProjWeight,
    /// Mamba's `dt_proj.bias`.
    DtProjBias,
    /// Mamba's `A_log` `[d_inner, N]`.
    ALog,
    /// Mamba's skip `D`.
    Skip,
    /// `norm.proprio_mean`.
    ProprioMean,
    /// `norm.proprio_std`.
    ProprioStd,
    /// `norm.action_mean`.
    ActionMean,
    /// `norm.action_std`.
    ActionStd,
}

/// One expected tensor: its key, shape and role.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// The safetensors key.
    pub name: String,
    /// The PyTorch shape.
    pub shape: Vec<usize>,
    /// What the tensor is.
    pub role: TensorRole,
}

impl TensorSpec {
    fn new(name: String, shape: &[usize], role: TensorRole) -> Self {
        Self {
            name,
            shape: shape.to_vec(),
            role,
        }
    }

    /// Elements, the product of the shape; `None` when it overflows.
    pub fn checked_len(&self) -> Option<usize> {
        self.shape.iter().try_fold(1usize, |p, &d| p.checked_mul(d))
    }
}

// ------------------------------------------------------------ backbone --

/// Which convolution of the backbone a step is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ConvRole {
    /// The 7×7/2 stem, `backbone.conv1` + `backbone.bn1`, then ReLU.
    Stem,
    /// A BasicBlock's first 3×3 conv (`conv1` + `bn1`), then ReLU.
    Conv1(BlockId),
    /// A BasicBlock's second 3×3 conv (`conv2` + `bn2`), then the residual
    /// add, then ReLU.
    Conv2(BlockId),
    /// The 1×1/2 shortcut (`downsample.0` + `downsample.1`), no ReLU.
    Downsample(BlockId),
}

/// A BasicBlock's place: `backbone.layer{stage+1}.{index}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BlockId {
    /// Stage, 0..4 (`layer1` is 0).
    pub stage: usize,
    /// Block within the stage, 0..2.
    pub index: usize,
}

impl BlockId {
    /// `backbone.layer{stage+1}.{index}`.
    pub fn prefix(&self) -> String {
        format!("backbone.layer{}.{}", self.stage + 1, self.index)
    }
}

/// One convolution of the backbone, BatchNorm folded in (MODEL.md step 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvStep {
    /// Which convolution it is (names its tensors).
    pub role: ConvRole,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel, stride and padding.
    pub window: Window,
    /// The input map (`c == cin`).
    pub input: MapShape,
    /// The output map (`c == cout`).
    pub output: MapShape,
}

impl ConvStep {
    fn new(role: ConvRole, input: MapShape, cout: usize, window: Window) -> Option<Self> {
        let (h, w) = window.out_hw(input.h, input.w)?;
        Some(Self {
            role,
            cin: input.c,
            cout,
            window,
            input,
            output: MapShape::new(h, w, cout),
        })
    }

    /// The convolution's key prefix, e.g. `backbone.layer2.0.downsample.0`.
    pub fn conv_prefix(&self) -> String {
        match self.role {
            ConvRole::Stem => "backbone.conv1".into(),
            ConvRole::Conv1(b) => format!("{}.conv1", b.prefix()),
            ConvRole::Conv2(b) => format!("{}.conv2", b.prefix()),
            ConvRole::Downsample(b) => format!("{}.downsample.0", b.prefix()),
        }
    }

    /// Its BatchNorm's key prefix, e.g. `backbone.layer2.0.downsample.1`.
    pub fn bn_prefix(&self) -> String {
        match self.role {
            ConvRole::Stem => "backbone.bn1".into(),
            ConvRole::Conv1(b) => format!("{}.bn1", b.prefix()),
            ConvRole::Conv2(b) => format!("{}.bn2", b.prefix()),
            ConvRole::Downsample(b) => format!("{}.downsample.1", b.prefix()),
        }
    }

    /// The weight's PyTorch shape `[Cout, Cin, k, k]`.
    pub fn weight_shape(&self) -> [usize; 4] {
        let k = self.window.kernel;
        [self.cout, self.cin, k, k]
    }

    /// True when a ReLU follows (every convolution but the shortcut).
    pub fn relu(&self) -> bool {
        !matches!(self.role, ConvRole::Downsample(_))
    }

    /// True when the block's shortcut is added before the ReLU (`conv2`).
    pub fn adds_residual(&self) -> bool {
        matches!(self.role, ConvRole::Conv2(_))
    }

    /// Values of the input with its zero border, `(h+2p)·(w+2p)·Cin`;
    /// `None` when it overflows.
    pub fn padded_input_len(&self) -> Option<usize> {
        let p2 = self.window.pad.checked_mul(2)?;
        let h = self.input.h.checked_add(p2)?;
        let w = self.input.w.checked_add(p2)?;
        MapShape::new(h, w, self.cin).checked_len()
    }

    /// Multiply-adds of one call (saturating).
    pub fn macs(&self) -> usize {
        let k = self.window.kernel;
        self.output
            .len()
            .saturating_mul(k * k)
            .saturating_mul(self.cin)
    }

    /// The weight and the four BatchNorm tensors, in checkpoint order.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        self.specs().to_vec()
    }

    /// [`ConvStep::tensors`] as the fixed list [`ConvStep::load`] takes.
    fn specs(&self) -> [TensorSpec; 5] {
        let bn = self.bn_prefix();
        let residual_branch = matches!(self.role, ConvRole::Conv2(_));
        let bn_spec =
            |i: usize, role| TensorSpec::new(format!("{bn}.{}", BN_PARTS[i]), &[self.cout], role);
        [
            TensorSpec::new(
                format!("{}.weight", self.conv_prefix()),
                &self.weight_shape(),
                TensorRole::ConvWeight,
            ),
            bn_spec(0, TensorRole::BnWeight { residual_branch }),
            bn_spec(1, TensorRole::BnBias),
            bn_spec(2, TensorRole::BnMean),
            bn_spec(3, TensorRole::BnVar),
        ]
    }

    /// Take this convolution's tensors and fold its BatchNorm in (with the
    /// metadata's epsilon).
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<ConvBn, LoadError> {
        let [weight, gamma, beta, mean, var] = t.take_n(&self.specs())?;
        let Window { stride, pad, .. } = self.window;
        Ok(fold_batch_norm(
            weight,
            &gamma.data,
            &beta.data,
            &mean.data,
            &var.data,
            t.eps,
            stride,
            pad,
        ))
    }

    /// A folded convolution against this step: window, channels and every
    /// vector's length.
    pub fn check(&self, c: &ConvBn) -> Result<(), WeightsMismatch> {
        let shape = self.weight_shape();
        let n = shape.iter().product::<usize>();
        let planned = (self.cout, self.cin, self.window);
        let held = (c.cout, c.cin, Window::new(c.kernel, c.stride, c.pad));
        let lens = [
            c.weight.data.len(),
            c.folded_weight.len(),
            c.scale.len(),
            c.bias.len(),
        ];
        if planned != held || c.weight.shape != shape || lens != [n, n, self.cout, self.cout] {
            return Err(WeightsMismatch {
                tensor: format!("{}.weight", self.conv_prefix()),
                expected: format!(
                    "shape {shape:?}, stride {}, pad {}, {} folded values and {} BN channels",
                    self.window.stride, self.window.pad, n, self.cout
                ),
                actual: format!(
                    "shape {:?}, stride {}, pad {}, {} folded values and {}/{} BN scales/biases",
                    c.weight.shape, c.stride, c.pad, lens[1], lens[2], lens[3]
                ),
            });
        }
        Ok(())
    }

    /// Its multiply-adds; the weight, the input, the output and (for
    /// `conv2`) the residual moved once.
    pub fn cost(&self) -> Cost {
        let maps = [
            self.input.len(),
            self.output.len(),
            if self.adds_residual() {
                self.output.len()
            } else {
                0
            },
        ];
        let moved = maps
            .into_iter()
            .fold(values(&self.tensors()), usize::saturating_add);
        Cost::new(self.macs(), moved)
    }
}

/// The stem's 3×3/2 max-pool (padding never wins: it is -∞).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoolStep {
    /// Kernel, stride and padding ([`POOL_WINDOW`]).
    pub window: Window,
    /// The stem's output.
    pub input: MapShape,
    /// The pooled map.
    pub output: MapShape,
}

/// One BasicBlock: `relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))`,
/// the shortcut being `downsample(x)` where the block changes the size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BlockStep {
    /// Where it sits.
    pub id: BlockId,
    /// First 3×3 conv (stride 2 in the first block of layers 2–4).
    pub conv1: ConvStep,
    /// Second 3×3 conv, stride 1, with the residual add.
    pub conv2: ConvStep,
    /// The 1×1/2 shortcut in the first block of layers 2–4.
    pub downsample: Option<ConvStep>,
    /// The block's input map.
    pub input: MapShape,
    /// The block's output map.
    pub output: MapShape,
}

impl BlockStep {
    /// The block's convolutions in execution order: conv1, the shortcut
    /// (if any), conv2.
    pub fn convs(&self) -> impl Iterator<Item = &ConvStep> {
        std::iter::once(&self.conv1)
            .chain(self.downsample.as_ref())
            .chain(std::iter::once(&self.conv2))
    }

    /// Take the block's convolutions.
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<BasicBlock, LoadError> {
        Ok(BasicBlock {
            conv1: self.conv1.load(t)?,
            conv2: self.conv2.load(t)?,
            downsample: self.downsample.map(|d| d.load(t)).transpose()?,
        })
    }

    /// A held block against this step: each convolution, and a shortcut
    /// exactly where the plan has one.
    pub fn check(&self, b: &BasicBlock) -> Result<(), WeightsMismatch> {
        self.conv1.check(&b.conv1)?;
        self.conv2.check(&b.conv2)?;
        match (&b.downsample, &self.downsample) {
            (Some(c), Some(s)) => s.check(c),
            (None, None) => Ok(()),
            (have, _) => {
                let what = |p: bool| if p { "a shortcut" } else { "no shortcut" };
                Err(WeightsMismatch {
                    tensor: format!("{}.downsample", self.id.prefix()),
                    expected: what(have.is_none()).into(),
                    actual: what(have.is_some()).into(),
                })
            }
        }
    }
}

/// One ResNet BasicBlock.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    /// First 3×3 conv (stride 2 in the first block of layers 2–4).
    pub conv1: ConvBn,
    /// Second 3×3 conv.
    pub conv2: ConvBn,
    /// 1×1/2 shortcut conv in the first block of layers 2–4.
    pub downsample: Option<ConvBn>,
}

/// ResNet-18 up to layer4.
#[derive(Debug, Clone)]
pub struct ResNet18 {
    /// 7×7/2 stem.
    pub conv1: ConvBn,
    /// layer1..layer4, two blocks each, in order.
    pub blocks: Vec<BasicBlock>,
}

/// ResNet-18 up to layer4 for one frame size (MODEL.md step 2).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BackbonePlan {
    /// The normalised frame, `H×W×3`.
    pub frame: MapShape,
    /// The 7×7/2 stem.
    pub stem: ConvStep,
    /// The 3×3/2 max-pool.
    pub pool: PoolStep,
    /// layer1..layer4, [`BLOCKS_PER_STAGE`] blocks each, in order.
    pub blocks: Vec<BlockStep>,
    /// The features, `Hf×Wf×512`.
    pub output: MapShape,
}

impl BackbonePlan {
    /// The walk for an `h×w` frame. Every side of at least 1 pixel has a
    /// plan (a window never leaves a side empty); a side of 0 is an error.
    pub fn new(h: usize, w: usize) -> Result<Self, ConfigError> {
        let side = |key: &'static str, value: usize| ConfigError::OutOfRange {
            key,
            value,
            min: 1,
            max: usize::MAX,
            why: "a frame side of the backbone is at least one pixel",
        };
        if h == 0 {
            return Err(side("image_height", h));
        }
        if w == 0 {
            return Err(side("image_width", w));
        }
        // With both sides ≥ 1 no window below returns `None`: each has
        // 2·pad + 1 ≥ kernel, and a stride-1 window keeps the size.
        let frame = MapShape::new(h, w, FRAME_CHANNELS);
        let empty = || side("image_height", h.min(w));
        let stem =
            ConvStep::new(ConvRole::Stem, frame, STEM_CHANNELS, STEM_WINDOW).ok_or_else(empty)?;
        let (ph, pw) = POOL_WINDOW
            .out_hw(stem.output.h, stem.output.w)
            .ok_or_else(empty)?;
        let pool = PoolStep {
            window: POOL_WINDOW,
            input: stem.output,
            output: MapShape::new(ph, pw, STEM_CHANNELS),
        };
        let mut blocks = Vec::with_capacity(STAGE_CHANNELS.len() * BLOCKS_PER_STAGE);
        let mut x = pool.output;
        for (stage, &c) in STAGE_CHANNELS.iter().enumerate() {
            for index in 0..BLOCKS_PER_STAGE {
                let block = Self::block(BlockId { stage, index }, x, c).ok_or_else(empty)?;
                x = block.output;
                blocks.push(block);
            }
        }
        Ok(Self {
            frame,
            stem,
            pool,
            blocks,
            output: x,
        })
    }

    /// One BasicBlock on an input map `x` with `c` output channels.
    fn block(id: BlockId, x: MapShape, c: usize) -> Option<BlockStep> {
        let stride = if id.index == 0 && id.stage > 0 { 2 } else { 1 };
        let conv1 = ConvStep::new(ConvRole::Conv1(id), x, c, Window::conv3x3(stride))?;
        let conv2 = ConvStep::new(ConvRole::Conv2(id), conv1.output, c, Window::conv3x3(1))?;
        let downsample = if stride == 2 {
            Some(ConvStep::new(
                ConvRole::Downsample(id),
                x,
                c,
                DOWNSAMPLE_WINDOW,
            )?)
        } else {
            None
        };
        Some(BlockStep {
            id,
            conv1,
            conv2,
            downsample,
            input: x,
            output: conv2.output,
        })
    }

    /// The backbone's output side for an input side `n` (0 for 0): the
    /// feature grid's rows for `n = H`, its columns for `n = W`.
    pub fn output_side(n: usize) -> usize {
        Self::new(n, 1).map_or(0, |p| p.output.h)
    }

    /// Every convolution in execution order: the stem, then each block's
    /// conv1, shortcut and conv2.
    pub fn convs(&self) -> impl Iterator<Item = &ConvStep> {
        std::iter::once(&self.stem).chain(self.blocks.iter().flat_map(BlockStep::convs))
    }

    /// Every backbone tensor, in checkpoint order (each block's conv1, conv2,
    /// then its shortcut).
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = self.stem.tensors();
        for b in &self.blocks {
            out.extend(b.conv1.tensors());
            out.extend(b.conv2.tensors());
            if let Some(ds) = &b.downsample {
                out.extend(ds.tensors());
            }
        }
        out
    }

    /// The stage the backbone ends.
    pub const STAGE: StageId = StageId::Features;

    /// Take the stem's and every block's tensors.
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<ResNet18, LoadError> {
        Ok(ResNet18 {
            conv1: self.stem.load(t)?,
            blocks: self
                .blocks
                .iter()
                .map(|b| b.load(t))
                .collect::<Result<_, _>>()?,
        })
    }

    /// A held ResNet against this walk: the block count, the stem and
    /// each block.
    pub fn check(&self, r: &ResNet18) -> Result<(), WeightsMismatch> {
        if r.blocks.len() != self.blocks.len() {
            let (e, a) = (self.blocks.len(), r.blocks.len());
            return Err(WeightsMismatch {
                tensor: "backbone".into(),
                expected: format!("{e} blocks"),
                actual: format!("{a} blocks"),
            });
        }
        self.stem.check(&r.conv1)?;
        self.blocks
            .iter()
            .zip(&r.blocks)
            .try_for_each(|(s, b)| s.check(b))
    }

    /// Every convolution's cost (the max-pool is not counted).
    pub fn cost(&self) -> Cost {
        self.convs().map(ConvStep::cost).sum()
    }

    /// Every activation map the walk produces (not the frame): the stem,
    /// the pool, and each convolution's output.
    pub fn activations(&self) -> impl Iterator<Item = MapShape> + '_ {
        std::iter::once(self.pool.output).chain(self.convs().map(|c| c.output))
    }

    /// Values of the largest activation map (not counting the frame).
    pub fn largest_activation(&self) -> Result<usize, ConfigError> {
        let frame = frame_inputs(self.frame.h, self.frame.w);
        self.activations().try_fold(0usize, |m, a| {
            let n = a.checked_len().ok_or_else(|| ConfigError::Overflow {
                what: "a backbone activation",
                inputs: frame(),
            })?;
            Ok(m.max(n))
        })
    }

    /// Values of the largest zero-bordered convolution input.
    pub fn largest_padded_input(&self) -> Result<usize, ConfigError> {
        let frame = frame_inputs(self.frame.h, self.frame.w);
        self.convs().try_fold(0usize, |m, c| {
            let n = c.padded_input_len().ok_or_else(|| ConfigError::Overflow {
                what: "a padded backbone input",
                inputs: frame(),
            })?;
            Ok(m.max(n))
        })
    }
}

/// `image_height = …, image_width = …`, for errors about the frame.
fn frame_inputs(h: usize, w: usize) -> impl Fn() -> String {
    move || format!("image_height = {h}, image_width = {w}")
}

// ----------------------------------------------------------- the sizes --

/// `a·b`, or an overflow error naming `what` and its inputs.
fn mul(
    what: &'static str,
    inputs: &dyn Fn() -> String,
    a: usize,
    b: usize,
) -> Result<usize, ConfigError> {
    a.checked_mul(b).ok_or_else(|| ConfigError::Overflow {
        what,
        inputs: inputs(),
    })
}

/// `a+b`, or an overflow error naming `what` and its inputs.
fn add(
    what: &'static str,
    inputs: &dyn Fn() -> String,
    a: usize,
    b: usize,
) -> Result<usize, ConfigError> {
    a.checked_add(b).ok_or_else(|| ConfigError::Overflow {
        what,
        inputs: inputs(),
    })
}

/// Every scalar size of the model, from the configuration and the
/// backbone's feature grid, with checked arithmetic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// Feature grid rows, Hf.
    pub feat_h: usize,
    /// Feature grid columns, Wf.
    pub feat_w: usize,
    /// Image tokens, `Hf·Wf`.
    pub image_tokens: usize,
    /// Token width, d.
    pub d_model: usize,
    /// Mamba inner width, `E·d`.
    pub d_inner: usize,
    /// SSM state size, N.
    pub d_state: usize,
    /// Δ rank, R.
    pub dt_rank: usize,
    /// Causal conv taps, K.
    pub d_conv: usize,
    /// `x_proj`'s output width, `R + 2N`.
    pub x_proj_width: usize,
    /// Proprioception width, `J+F`.
    pub proprio_width: usize,
    /// Proprioception samples, p.
    pub history: usize,
    /// Predicted actions, k.
    pub chunk: usize,
    /// Latent size, Z.
    pub latent_dim: usize,
    /// Joints, J.
    pub joints: usize,
    /// Encoder sequence length, `1 + p + Hf·Wf`.
    pub l1: usize,
    /// Decoder sequence length, `L1 + k`.
    pub l2: usize,
    /// Encoder blocks, N1.
    pub n_encoder_layers: usize,
    /// Decoder blocks, N2.
    pub n_decoder_layers: usize,
}

impl Dims {
    /// The sizes of `cfg` with the feature grid of `backbone`. An overflow
    /// is an error naming the size and the keys it comes from.
    pub fn new(cfg: &ModelConfig, backbone: &BackbonePlan) -> Result<Self, ConfigError> {
        let frame = frame_inputs(cfg.image_height, cfg.image_width);
        let (feat_h, feat_w) = (backbone.output.h, backbone.output.w);
        let image_tokens = mul("the image token count Hf·Wf", &frame, feat_h, feat_w)?;
        let d_inner = mul(
            "d_inner = expand·d_model",
            &|| format!("expand = {}, d_model = {}", cfg.expand, cfg.d_model),
            cfg.expand,
            cfg.d_model,
        )?;
        let proprio_width = add(
            "the proprioception width J+F",
            &|| format!("joints = {}, forces = {}", cfg.joints, cfg.forces),
            cfg.joints,
            cfg.forces,
        )?;
        let seq = || {
            format!(
                "history = {}, chunk = {}, {}",
                cfg.history,
                cfg.chunk,
                frame()
            )
        };
        let l1 = add("L1 = 1 + p + Hf·Wf", &seq, 1, cfg.history)
            .and_then(|v| add("L1 = 1 + p + Hf·Wf", &seq, v, image_tokens))?;
        let l2 = add("L2 = L1 + k", &seq, l1, cfg.chunk)?;
        let all = || cfg.describe();
        let what = "the x_proj width R + 2N";
        let x_proj_width = add(what, &all, cfg.dt_rank, mul(what, &all, 2, cfg.d_state)?)?;
        Ok(Self {
            feat_h,
            feat_w,
            image_tokens,
            d_model: cfg.d_model,
            d_inner,
            d_state: cfg.d_state,
            dt_rank: cfg.dt_rank,
            d_conv: cfg.d_conv,
            x_proj_width,
            proprio_width,
            history: cfg.history,
            chunk: cfg.chunk,
            latent_dim: cfg.latent_dim,
            joints: cfg.joints,
            l1,
            l2,
            n_encoder_layers: cfg.n_encoder_layers,
            n_decoder_layers: cfg.n_decoder_layers,
        })
    }
}

// -------------------------------------------------------- tokens, blocks --

/// A linear layer, `y = x Wᵀ + b`.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Param,
    /// `[out]`, absent for Mamba's bias-free projections.
    pub bias: Option<Param>,
}

impl Linear {
    /// Output features.
    pub fn out_features(&self) -> usize {
        self.weight.shape[0]
    }

    /// Input features.
    pub fn in_features(&self) -> usize {
        self.weight.shape[1]
    }
}

/// A linear layer `y = x Wᵀ (+ b)` applied to `rows` rows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinearStep {
    /// Key prefix, e.g. `image_proj` or `encoder.0.mixer.in_proj`.
    pub name: String,
    /// Input features.
    pub in_features: usize,
    /// Output features.
    pub out_features: usize,
    /// Whether it has a bias.
    pub bias: bool,
    /// Rows it is applied to in one step.
    pub rows: usize,
}

impl LinearStep {
    fn new(name: String, in_features: usize, out_features: usize, bias: bool, rows: usize) -> Self {
        Self {
            name,
            in_features,
            out_features,
            bias,
            rows,
        }
    }

    /// Multiply-adds of one step, `rows·in·out` (saturating).
    pub fn macs(&self) -> usize {
        self.rows
            .saturating_mul(self.in_features)
            .saturating_mul(self.out_features)
    }

    /// The weight `[out, in]` and, with a bias, the bias `[out]`.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = vec![self.weight_spec()];
        out.extend(self.bias.then(|| self.bias_spec()));
        out
    }

    fn weight_spec(&self) -> TensorSpec {
        TensorSpec::new(
            format!("{}.weight", self.name),
            &[self.out_features, self.in_features],
            TensorRole::LinearWeight,
        )
    }

    fn bias_spec(&self) -> TensorSpec {
        TensorSpec::new(
            format!("{}.bias", self.name),
            &[self.out_features],
            TensorRole::LinearBias,
        )
    }

    /// Take the weight and, with a bias, the bias.
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<Linear, LoadError> {
        let [weight] = t.take_n(&[self.weight_spec()])?;
        let bias = match self.bias {
            true => Some(t.take_n(&[self.bias_spec()])?),
            false => None,
        };
        Ok(Linear {
            weight,
            bias: bias.map(|[b]| b),
        })
    }

    /// A held linear layer against this step: the weight's shape, and a
    /// bias of the right length exactly where the plan has one.
    pub fn check(&self, l: &Linear) -> Result<(), WeightsMismatch> {
        let specs = self.tensors();
        match (self.bias, &l.bias) {
            (true, b) => check_held(&specs, &[held(&l.weight), held_bias(b)]),
            (false, b) => check_held(&specs, &[unbiased(&specs[0], &l.weight, b)?]),
        }
    }

    /// Its multiply-adds; the parameters, inputs and outputs moved once.
    pub fn cost(&self) -> Cost {
        let io = self
            .rows
            .saturating_mul(self.in_features.saturating_add(self.out_features));
        Cost::new(self.macs(), values(&self.tensors()).saturating_add(io))
    }
}

/// LayerNorm gain and bias.
#[derive(Debug, Clone)]
pub struct LayerNormParams {
    /// Gain `[d]`.
    pub weight: Param,
    /// Bias `[d]`.
    pub bias: Param,
}

/// A LayerNorm over `width` features.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LayerNormStep {
    /// Key prefix, e.g. `decoder.0.norm_feat`.
    pub name: String,
    /// Features, d.
    pub width: usize,
    /// Rows it normalises in one step.
    pub rows: usize,
}

impl LayerNormStep {
    /// Gain and bias, `[d]` each.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        self.specs().to_vec()
    }

    fn specs(&self) -> [TensorSpec; 2] {
        [
            TensorSpec::new(
                format!("{}.weight", self.name),
                &[self.width],
                TensorRole::NormWeight,
            ),
            TensorSpec::new(
                format!("{}.bias", self.name),
                &[self.width],
                TensorRole::NormBias,
            ),
        ]
    }

    /// Take the gain and the bias.
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<LayerNormParams, LoadError> {
        let [weight, bias] = t.take_n(&self.specs())?;
        Ok(LayerNormParams { weight, bias })
    }

    /// Held gain and bias against this step.
    pub fn check(&self, n: &LayerNormParams) -> Result<(), WeightsMismatch> {
        check_held(&self.specs(), &[held(&n.weight), held(&n.bias)])
    }
}

/// The token projections, `pos_embed` and `action_queries`, as
/// [`crate::plan::TokenPlan::load`] builds them (moved into
/// [`ModelWeights`]' fields of the same names).
#[derive(Debug, Clone)]
pub struct TokenParams {
    /// `[d, 512]`.
    pub image_proj: Linear,
    /// `[d, J+F]`.
    pub proprio_proj: Linear,
    /// `[d, Z]`.
    pub latent_proj: Linear,
    /// `[L1, d]`.
    pub pos_embed: Param,
    /// `[k, d]`.
    pub action_queries: Param,
}

/// Step 4: `[latent_proj(z)] ++ [proprio_proj(hn_t)] ++ [image_proj(f_s)]
/// + pos_embed`, the image tokens in central-aware scan order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenPlan {
    /// `latent_proj`, one row.
    pub latent_proj: LinearStep,
    /// `proprio_proj`, p rows.
    pub proprio_proj: LinearStep,
    /// `image_proj`, `Hf·Wf` rows of 512.
    pub image_proj: LinearStep,
    /// The feature grid the scan orders, `(Hf, Wf)`.
    pub grid: (usize, usize),
    /// `pos_embed`'s shape, `[L1, d]`.
    pub pos_embed: [usize; 2],
    /// `action_queries`' shape, `[k, d]` (appended before the decoder).
    pub action_queries: [usize; 2],
    /// The sequence, `L1×d`.
    pub output: [usize; 2],
}

impl TokenPlan {
    fn new(d: &Dims) -> Self {
        Self {
            latent_proj: LinearStep::new("latent_proj".into(), d.latent_dim, d.d_model, true, 1),
            proprio_proj: LinearStep::new(
                "proprio_proj".into(),
                d.proprio_width,
                d.d_model,
                true,
                d.history,
            ),
            image_proj: LinearStep::new(
                "image_proj".into(),
                FEATURE_CHANNELS,
                d.d_model,
                true,
                d.image_tokens,
            ),
            grid: (d.feat_h, d.feat_w),
            pos_embed: [d.l1, d.d_model],
            action_queries: [d.chunk, d.d_model],
            output: [d.l1, d.d_model],
        }
    }

    /// The stage token assembly ends.
    pub const STAGE: StageId = StageId::Tokens;

    /// The projections, `pos_embed` and `action_queries`, in checkpoint
    /// order.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = self.image_proj.tensors();
        out.extend(self.proprio_proj.tensors());
        out.extend(self.latent_proj.tensors());
        out.extend(self.embeddings());
        out
    }

    /// `pos_embed` and `action_queries`.
    fn embeddings(&self) -> [TensorSpec; 2] {
        [
            TensorSpec::new("pos_embed".into(), &self.pos_embed, TensorRole::PosEmbed),
            TensorSpec::new(
                "action_queries".into(),
                &self.action_queries,
                TensorRole::ActionQueries,
            ),
        ]
    }

    /// Take the projections and the embeddings.
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<TokenParams, LoadError> {
        let image_proj = self.image_proj.load(t)?;
        let proprio_proj = self.proprio_proj.load(t)?;
        let latent_proj = self.latent_proj.load(t)?;
        let [pos_embed, action_queries] = t.take_n(&self.embeddings())?;
        Ok(TokenParams {
            image_proj,
            proprio_proj,
            latent_proj,
            pos_embed,
            action_queries,
        })
    }

    /// The held projections and embeddings of `w` against this step.
    pub fn check(&self, w: &ModelWeights) -> Result<(), WeightsMismatch> {
        self.image_proj.check(&w.image_proj)?;
        self.proprio_proj.check(&w.proprio_proj)?;
        self.latent_proj.check(&w.latent_proj)?;
        check_held(
            &self.embeddings(),
            &[held(&w.pos_embed), held(&w.action_queries)],
        )
    }

    /// The three projections' cost.
    pub fn cost(&self) -> Cost {
        self.latent_proj.cost() + self.proprio_proj.cost() + self.image_proj.cost()
    }
}

/// One Mamba mixer (names and shapes of the reference layer).
#[derive(Debug, Clone)]
pub struct MambaParams {
    /// `[2*d_inner, d]`, no bias.
    pub in_proj: Linear,
    /// Depthwise causal conv weight `[d_inner, 1, K]`.
    pub conv1d_weight: Param,
    /// `[d_inner]`.
    pub conv1d_bias: Param,
    /// `[R + 2N, d_inner]`, no bias.
    pub x_proj: Linear,
    /// `[d_inner, R]` with bias `[d_inner]`.
    pub dt_proj: Linear,
    /// `[d_inner, N]`.
    pub a_log: Param,
    /// Skip `[d_inner]`.
    pub d: Param,
    /// `[d, d_inner]`, no bias.
    pub out_proj: Linear,
}

/// One Mamba mixer over `len` tokens (MODEL.md, "Mamba layer").
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MambaStep {
    /// Key prefix, e.g. `encoder.0.mixer`.
    pub name: String,
    /// d.
    pub d_model: usize,
    /// d_inner.
    pub d_inner: usize,
    /// N.
    pub d_state: usize,
    /// R.
    pub dt_rank: usize,
    /// K.
    pub d_conv: usize,
    /// Tokens it runs over.
    pub len: usize,
}

impl MambaStep {
    fn new(name: String, d: &Dims, len: usize) -> Self {
        Self {
            name,
            d_model: d.d_model,
            d_inner: d.d_inner,
            d_state: d.d_state,
            dt_rank: d.dt_rank,
            d_conv: d.d_conv,
            len,
        }
    }

    /// `x_proj`'s output width, `R + 2N` (saturating; exact in a plan).
    pub fn x_proj_width(&self) -> usize {
        self.dt_rank.saturating_add(self.d_state.saturating_mul(2))
    }

    /// The nine tensors of the reference layer, in checkpoint order.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        self.specs().to_vec()
    }

    /// [`MambaStep::tensors`] as the fixed list that [`MambaStep::load`]
    /// takes and [`MambaStep::check`] compares, in this order.
    fn specs(&self) -> [TensorSpec; 9] {
        let p = &self.name;
        let (d, di, n, r, k) = (
            self.d_model,
            self.d_inner,
            self.d_state,
            self.dt_rank,
            self.d_conv,
        );
        let spec =
            |leaf: &str, shape: &[usize], role| TensorSpec::new(format!("{p}.{leaf}"), shape, role);
        [
            spec(
                "in_proj.weight",
                &[di.saturating_mul(2), d],
                TensorRole::LinearWeight,
            ),
            spec("conv1d.weight", &[di, 1, k], TensorRole::Conv1dWeight),
            spec("conv1d.bias", &[di], TensorRole::Conv1dBias),
            spec(
                "x_proj.weight",
                &[self.x_proj_width(), di],
                TensorRole::LinearWeight,
            ),
            spec("dt_proj.weight", &[di, r], TensorRole::DtProjWeight),
            spec("dt_proj.bias", &[di], TensorRole::DtProjBias),
            spec("A_log", &[di, n], TensorRole::ALog),
            spec("D", &[di], TensorRole::Skip),
            spec("out_proj.weight", &[d, di], TensorRole::LinearWeight),
        ]
    }

    /// Take the layer's tensors (`in_proj`, `x_proj` and `out_proj` have
    /// no bias; `dt_proj` has one).
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<MambaParams, LoadError> {
        let [in_w, conv_w, conv_b, x_w, dt_w, dt_b, a_log, d, out_w] = t.take_n(&self.specs())?;
        let linear = |weight, bias| Linear { weight, bias };
        Ok(MambaParams {
            in_proj: linear(in_w, None),
            conv1d_weight: conv_w,
            conv1d_bias: conv_b,
            x_proj: linear(x_w, None),
            dt_proj: linear(dt_w, Some(dt_b)),
            a_log,
            d,
            out_proj: linear(out_w, None),
        })
    }

    /// A held layer against this step, tensor by tensor in list order.
    pub fn check(&self, m: &MambaParams) -> Result<(), WeightsMismatch> {
        let s = self.specs();
        let held = [
            unbiased(&s[0], &m.in_proj.weight, &m.in_proj.bias)?,
            held(&m.conv1d_weight),
            held(&m.conv1d_bias),
            unbiased(&s[3], &m.x_proj.weight, &m.x_proj.bias)?,
            held(&m.dt_proj.weight),
            held_bias(&m.dt_proj.bias),
            held(&m.a_log),
            held(&m.d),
            unbiased(&s[8], &m.out_proj.weight, &m.out_proj.bias)?,
        ];
        check_held(&s, &held)
    }

    /// Multiply-adds of the four projections over the layer's tokens
    /// (saturating; exact in a plan).
    pub fn projection_macs(&self) -> usize {
        let (d, di) = (self.d_model, self.d_inner);
        let per_token = [
            d.saturating_mul(di).saturating_mul(2),
            di.saturating_mul(self.x_proj_width()),
            self.dt_rank.saturating_mul(di),
            di.saturating_mul(d),
        ]
        .into_iter()
        .fold(0usize, usize::saturating_add);
        self.len.saturating_mul(per_token)
    }

    /// The projections, the causal conv1d (`K` taps per channel) and the
    /// scan's state update and read-out (`2·N` per channel) of every token;
    /// the parameters and the `len×d` input and output moved once.
    pub fn cost(&self) -> Cost {
        let di = self.d_inner;
        let per_token = di
            .saturating_mul(self.d_conv)
            .saturating_add(di.saturating_mul(self.d_state).saturating_mul(2));
        let macs = self
            .projection_macs()
            .saturating_add(self.len.saturating_mul(per_token));
        let io = self.len.saturating_mul(self.d_model).saturating_mul(2);
        Cost::new(macs, values(&self.tensors()).saturating_add(io))
    }
}

/// A Bidirectional Mamba block of the encoder.
#[derive(Debug, Clone)]
pub struct EncoderBlock {
    /// Pre-norm.
    pub norm: LayerNormParams,
    /// The mixer.
    pub mixer: MambaParams,
}

/// Step 5: a Bidirectional Mamba block, `x = flip(x + Mamba(LN(x)))` over
/// the L1 tokens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncoderStep {
    /// Block index, 0..N1.
    pub index: usize,
    /// `encoder.{i}.norm`.
    pub norm: LayerNormStep,
    /// `encoder.{i}.mixer`.
    pub mixer: MambaStep,
    /// Tokens, L1 (the whole sequence is flipped after the block).
    pub len: usize,
}

impl EncoderStep {
    fn new(index: usize, d: &Dims) -> Self {
        Self {
            index,
            norm: LayerNormStep {
                name: format!("encoder.{index}.norm"),
                width: d.d_model,
                rows: d.l1,
            },
            mixer: MambaStep::new(format!("encoder.{index}.mixer"), d, d.l1),
            len: d.l1,
        }
    }

    /// The stage the last encoder block ends.
    pub const STAGE: StageId = StageId::Encoded;

    /// The norm's and the mixer's tensors.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = self.norm.tensors();
        out.extend(self.mixer.tensors());
        out
    }

    /// Take the norm's and the mixer's tensors.
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<EncoderBlock, LoadError> {
        Ok(EncoderBlock {
            norm: self.norm.load(t)?,
            mixer: self.mixer.load(t)?,
        })
    }

    /// A held block against this step.
    pub fn check(&self, b: &EncoderBlock) -> Result<(), WeightsMismatch> {
        self.norm.check(&b.norm)?;
        self.mixer.check(&b.mixer)
    }

    /// The mixer's cost and the norm's parameters.
    pub fn cost(&self) -> Cost {
        self.mixer.cost() + Cost::new(0, values(&self.norm.tensors()))
    }
}

/// A Prefix Bidirectional Mamba block of the decoder (two-norm).
#[derive(Debug, Clone)]
pub struct DecoderBlock {
    /// LayerNorm of the first L1 (feature) tokens.
    pub norm_feat: LayerNormParams,
    /// LayerNorm of the last k (action) tokens.
    pub norm_act: LayerNormParams,
    /// The mixer.
    pub mixer: MambaParams,
}

/// Step 6: a Prefix Bidirectional Mamba block over L2 tokens,
/// `x = cond_flip(x + Mamba([LN_feat(x[..L1]) ++ LN_act(x[L1..])]))`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecoderStep {
    /// Block index, 0..N2.
    pub index: usize,
    /// `decoder.{j}.norm_feat`, over the first L1 tokens.
    pub norm_feat: LayerNormStep,
    /// `decoder.{j}.norm_act`, over the last k tokens.
    pub norm_act: LayerNormStep,
    /// `decoder.{j}.mixer`.
    pub mixer: MambaStep,
    /// Tokens, L2.
    pub len: usize,
    /// The flipped prefix, L1 (the k action tokens keep their place).
    pub prefix_len: usize,
}

impl DecoderStep {
    fn new(index: usize, d: &Dims) -> Self {
        let norm = |which: &str, rows| LayerNormStep {
            name: format!("decoder.{index}.{which}"),
            width: d.d_model,
            rows,
        };
        Self {
            index,
            norm_feat: norm("norm_feat", d.l1),
            norm_act: norm("norm_act", d.chunk),
            mixer: MambaStep::new(format!("decoder.{index}.mixer"), d, d.l2),
            len: d.l2,
            prefix_len: d.l1,
        }
    }

    /// The stage the last decoder block ends.
    pub const STAGE: StageId = StageId::ActionTokens;

    /// Both norms' and the mixer's tensors.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = self.norm_feat.tensors();
        out.extend(self.norm_act.tensors());
        out.extend(self.mixer.tensors());
        out
    }

    /// Take both norms' and the mixer's tensors.
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<DecoderBlock, LoadError> {
        Ok(DecoderBlock {
            norm_feat: self.norm_feat.load(t)?,
            norm_act: self.norm_act.load(t)?,
            mixer: self.mixer.load(t)?,
        })
    }

    /// A held block against this step.
    pub fn check(&self, b: &DecoderBlock) -> Result<(), WeightsMismatch> {
        self.norm_feat.check(&b.norm_feat)?;
        self.norm_act.check(&b.norm_act)?;
        self.mixer.check(&b.mixer)
    }

    /// The mixer's cost and both norms' parameters.
    pub fn cost(&self) -> Cost {
        let norms = values(&self.norm_feat.tensors()) + values(&self.norm_act.tensors());
        self.mixer.cost() + Cost::new(0, norms)
    }
}

/// Normalisation statistics of proprioception and actions.
#[derive(Debug, Clone)]
pub struct Normalization {
    /// `[J+F]`.
    pub proprio_mean: Vec<f32>,
    /// `[J+F]`, positive.
    pub proprio_std: Vec<f32>,
    /// `[J]`.
    pub action_mean: Vec<f32>,
    /// `[J]`, positive.
    pub action_std: Vec<f32>,
}

/// The head and the statistics, as [`crate::plan::HeadPlan::load`] builds
/// them (moved into [`ModelWeights`]' `head_norm`, `action_head` and
/// `norm`).
#[derive(Debug, Clone)]
pub struct HeadParams {
    /// Final LayerNorm on the action tokens.
    pub norm: LayerNormParams,
    /// `[J, d]`.
    pub action_head: Linear,
    /// Normalisation statistics.
    pub stats: Normalization,
}

/// Step 7: `a = action_head(LN_head(x_act)) · action_std + action_mean`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeadPlan {
    /// `head_norm`, over the k action tokens.
    pub norm: LayerNormStep,
    /// `action_head`, `d → J`, k rows.
    pub action_head: LinearStep,
    /// Proprioception width `J+F` of `norm.proprio_*`.
    pub proprio_width: usize,
    /// Joints, J, of `norm.action_*`.
    pub joints: usize,
}

impl HeadPlan {
    fn new(d: &Dims) -> Self {
        Self {
            norm: LayerNormStep {
                name: "head_norm".into(),
                width: d.d_model,
                rows: d.chunk,
            },
            action_head: LinearStep::new("action_head".into(), d.d_model, d.joints, true, d.chunk),
            proprio_width: d.proprio_width,
            joints: d.joints,
        }
    }

    /// The stages the head ends: the normalised actions, then the actions.
    pub const STAGES: [StageId; 2] = [StageId::ActionsNorm, StageId::Actions];

    /// `head_norm`, `action_head` and the four `norm.*` statistics.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = self.norm.tensors();
        out.extend(self.action_head.tensors());
        out.extend(self.statistics());
        out
    }

    /// The four `norm.*` statistics.
    fn statistics(&self) -> [TensorSpec; 4] {
        let (pw, j) = (self.proprio_width, self.joints);
        [
            ("norm.proprio_mean", pw, TensorRole::ProprioMean),
            ("norm.proprio_std", pw, TensorRole::ProprioStd),
            ("norm.action_mean", j, TensorRole::ActionMean),
            ("norm.action_std", j, TensorRole::ActionStd),
        ]
        .map(|(name, len, role)| TensorSpec::new(name.into(), &[len], role))
    }

    /// Take the norm, the action head and the statistics.
    pub fn load(&self, t: &mut Tensors<'_>) -> Result<HeadParams, LoadError> {
        let norm = self.norm.load(t)?;
        let action_head = self.action_head.load(t)?;
        let [pm, ps, am, sd] = t.take_n(&self.statistics())?;
        Ok(HeadParams {
            norm,
            action_head,
            stats: Normalization {
                proprio_mean: pm.data,
                proprio_std: ps.data,
                action_mean: am.data,
                action_std: sd.data,
            },
        })
    }

    /// The held head and statistics of `w` against this step (the
    /// statistics are plain vectors: only their lengths are held).
    pub fn check(&self, w: &ModelWeights) -> Result<(), WeightsMismatch> {
        self.norm.check(&w.head_norm)?;
        self.action_head.check(&w.action_head)?;
        let n = &w.norm;
        let len = |v: &Vec<f32>| (None, Some(v.len()));
        check_held(
            &self.statistics(),
            &[
                len(&n.proprio_mean),
                len(&n.proprio_std),
                len(&n.action_mean),
                len(&n.action_std),
            ],
        )
    }

    /// The action head's cost.
    pub fn cost(&self) -> Cost {
        self.action_head.cost()
    }
}

// ------------------------------------------------------ stages, buffers --

/// The part of the pipeline a traced stage ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    /// Steps 1–2: image normalisation and ResNet-18.
    Backbone,
    /// Steps 3–4: scan order and tokens.
    Tokens,
    /// Step 5: the encoder blocks.
    Encoder,
    /// Step 6: the decoder blocks.
    Decoder,
    /// Step 7: the head.
    Head,
}

impl Phase {
    /// Lower-case label.
    pub fn label(self) -> &'static str {
        match self {
            Phase::Backbone => "backbone",
            Phase::Tokens => "tokens",
            Phase::Encoder => "encoder",
            Phase::Decoder => "decoder",
            Phase::Head => "head",
        }
    }
}

/// One traced stage boundary: its id, fixture name, shape and phase.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StagePlan {
    /// The stage, as the plan step that ends it declares it.
    pub id: StageId,
    /// Its fixture name, [`StageId::name`].
    pub name: &'static str,
    /// Row-major shape, e.g. `[Hf, Wf, 512]` for `features`.
    pub shape: Vec<usize>,
    /// The phase that produces it.
    pub phase: Phase,
}

impl StagePlan {
    /// Values (saturating; exact in a plan).
    pub fn len(&self) -> usize {
        self.shape.iter().fold(1usize, |p, &d| p.saturating_mul(d))
    }

    /// True for a stage with no values.
    pub fn is_empty(&self) -> bool {
        self.shape.contains(&0)
    }
}

/// The six traced stages of `d`, in pipeline order.
fn stages(d: &Dims) -> Vec<StagePlan> {
    let shapes = [
        (vec![d.feat_h, d.feat_w, FEATURE_CHANNELS], Phase::Backbone),
        (vec![d.l1, d.d_model], Phase::Tokens),
        (vec![d.l1, d.d_model], Phase::Encoder),
        (vec![d.chunk, d.d_model], Phase::Decoder),
        (vec![d.chunk, d.joints], Phase::Head),
        (vec![d.chunk, d.joints], Phase::Head),
    ];
    StageId::ALL
        .into_iter()
        .zip(shapes)
        .map(|(id, (shape, phase))| StagePlan {
            id,
            name: id.name(),
            shape,
            phase,
        })
        .collect()
}

/// One Mamba layer's scratch, sized for the L2 tokens of a decoder block
/// and reused by every block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MambaBuffers {
    /// `in_proj` output `[L2, 2·d_inner]`.
    pub xz: usize,
    /// Conv + SiLU output `[L2, d_inner]`.
    pub u: usize,
    /// `x_proj` output `[L2, R + 2N]`.
    pub x_dbl: usize,
    /// Δ `[L2, d_inner]`.
    pub delta: usize,
    /// Scan output `[L2, d_inner]`.
    pub y: usize,
    /// Scan state staging `[L2, d_inner]`.
    pub scan: usize,
}

/// Sizes, in f32 values, of every buffer one step plans.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BufferPlan {
    /// The normalised frame, `H·W·3`.
    pub frame: usize,
    /// The largest backbone activation (not the frame).
    pub largest_activation: usize,
    /// The largest zero-bordered convolution input.
    pub largest_padded_input: usize,
    /// The scan-ordered features, `Hf·Wf·512`.
    pub features: usize,
    /// The normalised history, `p·(J+F)`.
    pub history: usize,
    /// One token sequence, `L2·d`.
    pub sequence: usize,
    /// One Mamba layer's scratch.
    pub mamba: MambaBuffers,
    /// The actions, `k·J` (normalised and not: two such buffers).
    pub actions: usize,
    /// Every planned float: the frame, four buffers of the largest
    /// backbone activation, the features and history, two sequences, the
    /// Mamba scratch and both action buffers.
    pub activation_floats: usize,
    /// `activation_floats · 4`.
    pub activation_bytes: usize,
}

impl BufferPlan {
    /// The buffers of `d` and `backbone`, checked; `all` names every key
    /// in an overflow error.
    pub fn new(
        d: &Dims,
        backbone: &BackbonePlan,
        all: &dyn Fn() -> String,
    ) -> Result<Self, ConfigError> {
        let frame_in = frame_inputs(backbone.frame.h, backbone.frame.w);
        let largest_activation = backbone.largest_activation()?;
        let largest_padded_input = backbone.largest_padded_input()?;
        let acts = "the planned activation floats";
        let m = |a, b| mul(acts, all, a, b);
        let frame = backbone
            .frame
            .checked_len()
            .ok_or_else(|| ConfigError::Overflow {
                what: acts,
                inputs: frame_in(),
            })?;
        let di_l2 = m(d.l2, d.d_inner)?;
        let mamba = MambaBuffers {
            xz: m(di_l2, 2)?,
            u: di_l2,
            x_dbl: m(d.l2, d.x_proj_width)?,
            delta: di_l2,
            y: di_l2,
            scan: di_l2,
        };
        let features = m(d.image_tokens, FEATURE_CHANNELS)?;
        let history = m(d.history, d.proprio_width)?;
        let sequence = m(d.l2, d.d_model)?;
        let actions = m(d.chunk, d.joints)?;
        let terms = [
            frame,
            m(4, largest_activation)?,
            features,
            history,
            m(2, sequence)?,
            mamba.xz,
            mamba.u,
            mamba.delta,
            mamba.y,
            mamba.scan,
            mamba.x_dbl,
            m(2, actions)?,
        ];
        let activation_floats = terms
            .into_iter()
            .try_fold(0usize, |s, t| add(acts, all, s, t))?;
        Ok(Self {
            frame,
            largest_activation,
            largest_padded_input,
            features,
            history,
            sequence,
            mamba,
            actions,
            activation_floats,
            activation_bytes: m(activation_floats, 4)?,
        })
    }
}

/// Elements of every tensor in `specs` together, checked.
fn count(specs: &[TensorSpec], all: &dyn Fn() -> String) -> Result<usize, ConfigError> {
    let what = "the parameter count";
    specs.iter().try_fold(0usize, |s, t| {
        let n = t.checked_len().ok_or_else(|| ConfigError::Overflow {
            what,
            inputs: all(),
        })?;
        add(what, all, s, n)
    })
}

/// Elements of every tensor of the contract for `d` and `backbone`,
/// checked; the blocks are counted from one block's tensor list times the
/// number of blocks, so nothing is built per block.
pub fn parameter_count(
    d: &Dims,
    backbone: &BackbonePlan,
    all: &dyn Fn() -> String,
) -> Result<usize, ConfigError> {
    let what = "the parameter count";
    let encoder = mul(
        what,
        all,
        d.n_encoder_layers,
        count(&EncoderStep::new(0, d).tensors(), all)?,
    )?;
    let decoder = mul(
        what,
        all,
        d.n_decoder_layers,
        count(&DecoderStep::new(0, d).tensors(), all)?,
    )?;
    [
        count(&backbone.tensors(), all)?,
        count(&TokenPlan::new(d).tensors(), all)?,
        encoder,
        decoder,
        count(&HeadPlan::new(d).tensors(), all)?,
    ]
    .into_iter()
    .try_fold(0usize, |s, t| add(what, all, s, t))
}

// ------------------------------------------------------------ the plan --

/// The cost of one step in the three parts the executors time
/// (`StepTiming` in the engine): the backbone; token assembly and the
/// encoder; the decoder and the head.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepCost {
    /// [`BackbonePlan::cost`].
    pub backbone: Cost,
    /// [`TokenPlan::cost`] and every [`EncoderStep::cost`].
    pub encoder: Cost,
    /// Every [`DecoderStep::cost`] and [`HeadPlan::cost`].
    pub decoder: Cost,
}

impl StepCost {
    /// The whole step.
    pub fn total(&self) -> Cost {
        self.backbone + self.encoder + self.decoder
    }
}

/// Every weight of the decoder, validated.
#[derive(Debug, Clone)]
pub struct ModelWeights {
    /// The sizes from the metadata.
    pub config: ModelConfig,
    /// ResNet-18 with folded BatchNorm.
    pub backbone: ResNet18,
    /// `[d, 512]`.
    pub image_proj: Linear,
    /// `[d, J+F]`.
    pub proprio_proj: Linear,
    /// `[d, Z]`.
    pub latent_proj: Linear,
    /// `[L1, d]`.
    pub pos_embed: Param,
    /// `[k, d]`.
    pub action_queries: Param,
    /// N1 blocks.
    pub encoder: Vec<EncoderBlock>,
    /// N2 blocks.
    pub decoder: Vec<DecoderBlock>,
    /// Final LayerNorm on the action tokens.
    pub head_norm: LayerNormParams,
    /// `[J, d]`.
    pub action_head: Linear,
    /// Normalisation statistics.
    pub norm: Normalization,
    /// Number of parameters per part, from the file (running stats included).
    pub parameter_counts: Vec<(Part, usize)>,
    /// Stored dtypes and how many tensors use each.
    pub dtype_counts: Vec<(DType, usize)>,
}

/// The whole decoder for one validated configuration, in execution order.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelPlan {
    /// The configuration it was built from.
    pub config: ModelConfig,
    /// Every scalar size.
    pub dims: Dims,
    /// Steps 1–2 at the configuration's frame size.
    pub backbone: BackbonePlan,
    /// Steps 3–4.
    pub tokens: TokenPlan,
    /// Step 5, N1 blocks.
    pub encoder: Vec<EncoderStep>,
    /// Step 6, N2 blocks.
    pub decoder: Vec<DecoderStep>,
    /// Step 7.
    pub head: HeadPlan,
    /// The traced stages, in order ([`STAGE_NAMES`]).
    pub stages: Vec<StagePlan>,
    /// Buffer sizes.
    pub buffers: BufferPlan,
    /// Elements of every tensor of the contract.
    pub parameters: usize,
}

impl ModelPlan {
    /// The plan of `cfg` at its own frame size (`image_height×image_width`;
    /// frames of other sizes are resized to it first). The configuration
    /// is validated first ([`ModelConfig::validate`]), so nothing is built
    /// from an out-of-range size.
    pub fn new(cfg: &ModelConfig) -> Result<Self, ConfigError> {
        let sizes = cfg.validate()?;
        let backbone = BackbonePlan::new(cfg.image_height, cfg.image_width)?;
        let dims = Dims::new(cfg, &backbone)?;
        let buffers = BufferPlan::new(&dims, &backbone, &|| cfg.describe())?;
        Ok(Self {
            config: cfg.clone(),
            tokens: TokenPlan::new(&dims),
            encoder: (0..dims.n_encoder_layers)
                .map(|i| EncoderStep::new(i, &dims))
                .collect(),
            decoder: (0..dims.n_decoder_layers)
                .map(|j| DecoderStep::new(j, &dims))
                .collect(),
            head: HeadPlan::new(&dims),
            stages: stages(&dims),
            buffers,
            parameters: sizes.parameters,
            dims,
            backbone,
        })
    }

    /// Every tensor the contract requires, in checkpoint order: backbone,
    /// tokens, encoder blocks, decoder blocks, head and statistics.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        self.tensors_by_part().into_iter().map(|(_, t)| t).collect()
    }

    /// [`ModelPlan::tensors`], each with the part of the model whose step
    /// lists it (the head's statistics are [`Part::Normalization`]).
    pub fn tensors_by_part(&self) -> Vec<(Part, TensorSpec)> {
        let mut out = Vec::new();
        let mut add = |part: Part, specs: Vec<TensorSpec>| {
            out.extend(specs.into_iter().map(|t| {
                let statistic = matches!(
                    t.role,
                    TensorRole::ProprioMean
                        | TensorRole::ProprioStd
                        | TensorRole::ActionMean
                        | TensorRole::ActionStd
                );
                (if statistic { Part::Normalization } else { part }, t)
            }))
        };
        add(Part::Backbone, self.backbone.tensors());
        add(Part::Tokens, self.tokens.tensors());
        for e in &self.encoder {
            add(Part::Encoder, e.tensors());
        }
        for d in &self.decoder {
            add(Part::Decoder, d.tensors());
        }
        add(Part::Head, self.head.tensors());
        out
    }

    /// Every step takes its own tensors from `t` (read and checked
    /// against [`ModelPlan::tensors`]): the model's weights, with the
    /// file's counts.
    pub(crate) fn load_weights(
        &self,
        t: &mut Tensors<'_>,
        parameter_counts: Vec<(Part, usize)>,
        dtype_counts: Vec<(DType, usize)>,
    ) -> Result<ModelWeights, LoadError> {
        let tokens = self.tokens.load(t)?;
        let encoder = self
            .encoder
            .iter()
            .map(|e| e.load(t))
            .collect::<Result<_, LoadError>>()?;
        let decoder = self
            .decoder
            .iter()
            .map(|d| d.load(t))
            .collect::<Result<_, LoadError>>()?;
        let head = self.head.load(t)?;
        Ok(ModelWeights {
            backbone: self.backbone.load(t)?,
            image_proj: tokens.image_proj,
            proprio_proj: tokens.proprio_proj,
            latent_proj: tokens.latent_proj,
            pos_embed: tokens.pos_embed,
            action_queries: tokens.action_queries,
            encoder,
            decoder,
            head_norm: head.norm,
            action_head: head.action_head,
            norm: head.stats,
            parameter_counts,
            dtype_counts,
            config: self.config.clone(),
        })
    }

    /// Every step checks its held weights in `w` ([`ModelWeights::check_plan`]).
    pub fn check_weights(&self, w: &ModelWeights) -> Result<(), WeightsMismatch> {
        let bad = |tensor: &str, expected: String, actual: String| {
            Err(WeightsMismatch {
                tensor: tensor.to_string(),
                expected,
                actual,
            })
        };
        if w.config != self.config {
            return bad(
                "config",
                format!("{:?}", self.config),
                format!("{:?}", w.config),
            );
        }
        self.backbone.check(&w.backbone)?;
        for (part, planned, held) in [
            ("encoder", self.encoder.len(), w.encoder.len()),
            ("decoder", self.decoder.len(), w.decoder.len()),
        ] {
            if planned != held {
                return bad(part, format!("{planned} blocks"), format!("{held} blocks"));
            }
        }
        self.tokens.check(w)?;
        for (step, block) in self.encoder.iter().zip(&w.encoder) {
            step.check(block)?;
        }
        for (step, block) in self.decoder.iter().zip(&w.decoder) {
            step.check(block)?;
        }
        self.head.check(w)
    }

    /// The cost of one step, from each step's own [`Cost`], split as the
    /// executors time a step.
    pub fn cost(&self) -> StepCost {
        StepCost {
            backbone: self.backbone.cost(),
            encoder: self.tokens.cost() + self.encoder.iter().map(EncoderStep::cost).sum(),
            decoder: self.decoder.iter().map(DecoderStep::cost).sum::<Cost>() + self.head.cost(),
        }
    }

    /// The traced stage called `name`.
    pub fn stage(&self, name: &str) -> Option<&StagePlan> {
        self.stages.iter().find(|s| s.name == name)
    }

    /// The traced stage `id` (a plan built by [`ModelPlan::new`] has every
    /// one of [`StageId::ALL`]).
    pub fn stage_of(&self, id: StageId) -> Option<&StagePlan> {
        self.stages.iter().find(|s| s.id == id)
    }
}

#[cfg(test)]
mod tests;
