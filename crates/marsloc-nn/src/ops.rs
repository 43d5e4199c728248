//! Custom burn operations for training on the CPU backend (burn's backend
//! extension): a depthwise 3 x 3 convolution with "same" padding, and
//! training-mode batch norm with ReLU6 fused, whose forward passes and
//! gradients run on the core's planar kernels
//! ([`marsloc_core::engine::planar`]); 1 x 1 layers as matrix products
//! over the batch's images gathered ([`pointwise`]); and
//! full 3 x 3 convolutions (the dense matcher's layers, the thesis
//! network's stem) as nine shifted matrix products
//! ([`marsloc_core::engine::conv3x3`]).
//!
//! Why: on burn-flex a depthwise layer's weight gradient goes through
//! burn's generic grouped-convolution path, one group at a time with a
//! transposed copy of the input each, and was the largest single cost of a
//! training step (`../shared/notes/burn-on-cpu.md`); batch statistics and
//! their gradients went through transposed copies of the activation. Here
//! every (image, channel) plane is one call of a vectorised kernel, spread
//! over rayon's threads, and each output value is summed in a fixed order,
//! so a step's result does not depend on the thread count.
//!
//! The model stays one burn model: [`depthwise3x3`], [`conv3x3`], [`pointwise`] and [`batch_norm_train`]
//! take and return ordinary tensors, record their own backward steps on an
//! autodiff device, and are used only where they run (a Flex device, plain
//! or autodiff; [`runs_here`]). Elsewhere (CUDA, wgpu) the model keeps
//! burn's own layers, which compute the same functions.

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{
    Autodiff, Backend, Dispatch, DispatchDevice, ExtensionType, Flex, TensorMetadata,
    backend_extension,
};
use burn::nn::BatchNorm;
use burn::tensor::{Device, Shape, Tensor, TensorData};
use marsloc_core::engine::conv3x3::{self, Conv3x3};
use marsloc_core::engine::kernels::{Geometry, matmul_strided};
use marsloc_core::engine::planar::{
    ChannelNorm, PlaneScratch, batch_norm_plane, batch_norm_plane_pass, batch_norm_plane_sums,
    batch_norm_plane_x_grad, channel_moments, depthwise_plane, depthwise_plane_w_grad,
    depthwise_plane_x_grad, depthwise_plane_x_grad_in_place,
};
use rayon::prelude::*;
use std::borrow::Cow;
use std::mem::MaybeUninit;
use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};

/// The backend operations this crate adds.
#[backend_extension(Flex, Autodiff)]
pub trait TrainingOps: Backend {
    /// Depthwise 3 x 3 convolution, no bias, "same" padding at `stride`:
    /// `x` is `[n, c, h, w]`, `weight` is `[c, 1, 3, 3]`.
    fn depthwise3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
    ) -> FloatTensor<Self>;

    /// Full 3 x 3 convolution, no bias, "same" zero padding at `stride`:
    /// `x` is `[n, cin, h, w]`, `weight` is `[cout, cin, 3, 3]`.
    fn conv3x3(x: FloatTensor<Self>, weight: FloatTensor<Self>, stride: usize)
    -> FloatTensor<Self>;

    /// 1 x 1 convolution, no bias: `x` is `[n, cin, h, w]`, `weight` is
    /// `[cout, cin, 1, 1]`.
    fn pointwise(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self>;

    /// Training-mode batch norm of `x` (`[n, c, h, w]`) with scale `gamma`
    /// and shift `beta` (`[c]`), then ReLU6 if `relu6`: the output and the
    /// batch's mean and biased variance per channel.
    fn batch_norm_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        relu6: bool,
    ) -> NormTrain<Self>;
}

/// What [`TrainingOps::batch_norm_train`] returns.
#[derive(ExtensionType)]
pub struct NormTrain<B: Backend> {
    /// The normalised (and activated) input.
    pub output: FloatTensor<B>,
    /// The batch mean per channel, `[c]`.
    pub mean: FloatTensor<B>,
    /// The batch's biased variance per channel, `[c]`.
    pub variance: FloatTensor<B>,
}

/// Whether [`depthwise3x3`] and [`batch_norm_train`] run on `device` (Flex,
/// with or without autodiff).
pub fn runs_here(device: &Device) -> bool {
    matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Flex(_)
    )
}

/// Which of this module's formulations the model uses where they run. All
/// are on by default; each computes the same function as burn's layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OwnOps {
    /// Depthwise 3 x 3 layers on [`depthwise3x3`].
    pub depthwise: bool,
    /// 1 x 1 layers as matrix products over gathered images ([`pointwise`]).
    pub pointwise: bool,
    /// Training-mode batch norm (and the ReLU6 after it) on [`batch_norm_train`].
    pub norm: bool,
    /// Full 3 x 3 layers (the stem) on [`conv3x3`].
    pub full: bool,
}

impl OwnOps {
    /// Everything on (the default).
    pub const ALL: Self = Self {
        depthwise: true,
        pointwise: true,
        norm: true,
        full: true,
    };
    /// Everything off: burn's own layers only.
    pub const NONE: Self = Self {
        depthwise: false,
        pointwise: false,
        norm: false,
        full: false,
    };
}

static DEPTHWISE: AtomicBool = AtomicBool::new(true);
static POINTWISE: AtomicBool = AtomicBool::new(true);
static NORM: AtomicBool = AtomicBool::new(true);
static FULL: AtomicBool = AtomicBool::new(true);

/// The formulations in use ([`set_own_ops`]).
pub fn own_ops() -> OwnOps {
    OwnOps {
        depthwise: DEPTHWISE.load(Ordering::Relaxed),
        pointwise: POINTWISE.load(Ordering::Relaxed),
        norm: NORM.load(Ordering::Relaxed),
        full: FULL.load(Ordering::Relaxed),
    }
}

/// Chooses the formulations for the whole process, so a benchmark can time
/// burn's own layers and these side by side in one run.
pub fn set_own_ops(ops: OwnOps) {
    DEPTHWISE.store(ops.depthwise, Ordering::Relaxed);
    POINTWISE.store(ops.pointwise, Ordering::Relaxed);
    NORM.store(ops.norm, Ordering::Relaxed);
    FULL.store(ops.full, Ordering::Relaxed);
}

/// A 1 x 1 convolution of `x` (`[n, cin, h, w]`) with `weight` (`[cout,
/// cin, 1, 1]`), no bias, as matrix products on the core's
/// [`matmul_strided`]; differentiable in both. Only for a device where
/// [`runs_here`].
///
/// Why not burn's `matmul` of the weight over the batch: its weight
/// gradient is one `cout x cin` product per image, summed afterwards (a
/// `[n, cout, cin]` intermediate, 52 MB for alpha 1.0's last layer at
/// batch 32), and each product packs the whole weight matrix again, which
/// for the deep layers' 3 x 3 and 5 x 5 maps costs as much as the product.
/// Here the images of a batch are gathered into products of about
/// [`PRODUCT_COLUMNS`] columns (one image per product where a map is that
/// large, so no copy), and the weight gradient is one product per such
/// group, summed in group order.
pub fn pointwise(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    let out = <Dispatch as TrainingOps>::pointwise(x.into_dispatch(), weight.into_dispatch());
    Tensor::from_dispatch(out)
}

/// Depthwise 3 x 3 convolution of `x` (`[n, c, h, w]`) with `weight`
/// (`[c, 1, 3, 3]`), no bias, "same" padding at `stride`, as burn's
/// `Conv2d` with `groups = c` and `PaddingConfig2d::Same` computes it;
/// differentiable in both. Only for a device where [`runs_here`].
pub fn depthwise3x3(x: Tensor<4>, weight: Tensor<4>, stride: usize) -> Tensor<4> {
    let out =
        <Dispatch as TrainingOps>::depthwise3x3(x.into_dispatch(), weight.into_dispatch(), stride);
    Tensor::from_dispatch(out)
}

/// Full 3 x 3 convolution of `x` (`[n, cin, h, w]`) with `weight` (`[cout,
/// cin, 3, 3]`), no bias, "same" zero padding at `stride` (burn's `Conv2d`
/// with `PaddingConfig2d::Same`; at stride 1 that is one cell all round),
/// on [`marsloc_core::engine::conv3x3`]; differentiable in both. The dense
/// matcher's layers and the thesis network's stem. Only for a device where
/// [`runs_here`].
pub fn conv3x3(x: Tensor<4>, weight: Tensor<4>, stride: usize) -> Tensor<4> {
    let out = <Dispatch as TrainingOps>::conv3x3(x.into_dispatch(), weight.into_dispatch(), stride);
    Tensor::from_dispatch(out)
}

/// Training-mode batch norm of `x` (`[n, c, h, w]`) by `bn`'s scale and
/// shift, then ReLU6 if `relu6`, updating `bn`'s running statistics as
/// burn's `BatchNorm::forward` does in training; differentiable in `x` and
/// both parameters. Only for a device where [`runs_here`].
pub fn batch_norm_train(bn: &BatchNorm, x: Tensor<4>, relu6: bool) -> Tensor<4> {
    let out = <Dispatch as TrainingOps>::batch_norm_train(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.epsilon,
        relu6,
    );
    let output = Tensor::<4>::from_dispatch(out.output);
    let device = output.device();
    let mean = Tensor::<1>::from_dispatch(out.mean).detach();
    let variance = Tensor::<1>::from_dispatch(out.variance).detach();
    let blend = |running: Tensor<1>, batch: Tensor<1>| {
        running
            .to_device(&device)
            .mul_scalar(1.0 - bn.momentum)
            .add(batch.mul_scalar(bn.momentum))
            .detach()
    };
    bn.running_mean
        .update(blend(bn.running_mean.value_sync(), mean));
    bn.running_var
        .update(blend(bn.running_var.value_sync(), variance));
    output
}

impl TrainingOps for Flex {
    fn depthwise3x3(x: FlexTensor, weight: FlexTensor, stride: usize) -> FlexTensor {
        let p = Planes::new(&x.shape(), &weight.shape(), stride);
        let x = x.to_contiguous();
        let xs = f32s(&x);
        let kernels = kernels(&weight, p.c);
        let (out, _) = written_in_chunks(
            p.n * p.c * p.g.oh * p.g.ow,
            (p.out_len(), p.min_planes()),
            PlaneScratch::default,
            |scratch, i, o| depthwise_plane(&p.g, p.input(xs, i), &kernels[i % p.c], o, scratch),
        );
        tensor(out, [p.n, p.c, p.g.oh, p.g.ow])
    }

    fn conv3x3(x: FlexTensor, weight: FlexTensor, stride: usize) -> FlexTensor {
        let (n, s) = full_shape(&x.shape(), &weight.shape(), stride);
        let (x, weight) = (x.to_contiguous(), weight.to_contiguous());
        let (xs, ws) = (f32s(&x), f32s(&weight));
        let (plane_in, plane_out) = (s.cin * s.h * s.w, s.cout * s.out_plane());
        let (out, _) = written_in_chunks(
            n * plane_out,
            (plane_out, 1),
            || (),
            |_, i, y| {
                let xp = conv3x3::pad(&s, &xs[i * plane_in..][..plane_in]);
                conv3x3::forward(&s, &xp, ws, y);
            },
        );
        let g = s.geometry();
        tensor(out, [n, s.cout, g.oh, g.ow])
    }

    fn pointwise(x: FlexTensor, weight: FlexTensor) -> FlexTensor {
        let p = PointwiseShape::new(&x.shape(), &weight.shape());
        let (x, weight) = (x.to_contiguous(), weight.to_contiguous());
        let (xs, ws) = (f32s(&x), f32s(&weight));
        let (out, _) = written_in_chunks(
            p.n * p.cout * p.hw,
            (p.group() * p.cout * p.hw, 1),
            || (),
            |_, k, y| {
                let images = p.images(k);
                let xg = gather(xs, p.cin, p.hw, images.clone());
                let cols = images.len() * p.hw;
                into_gathered(y, p.cout, p.hw, images.len(), |yg| {
                    product_rows((p.cout, cols, p.cin), (ws, p.cin, 1), (&xg, cols, 1), yg)
                });
            },
        );
        tensor(out, [p.n, p.cout, p.h, p.w])
    }

    fn batch_norm_train(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
        relu6: bool,
    ) -> NormTrain<Self> {
        let (output, norms, variance) = norm_forward(&x, &gamma, &beta, epsilon, relu6);
        let (mean, variance) = norm_stats(&norms, variance);
        NormTrain {
            output,
            mean,
            variance,
        }
    }
}

/// Training-mode batch norm on Flex: the output and each channel's
/// statistics and parameters (what the backward step needs).
fn norm_forward(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    epsilon: f64,
    relu6: bool,
) -> (FlexTensor, Vec<ChannelNorm>, Vec<f32>) {
    let [n, c, h, w] = dims4(&x.shape(), "input");
    let plane = h * w;
    let x = x.to_contiguous();
    let xs = f32s(&x);
    let (gamma, beta) = (gamma.to_contiguous(), beta.to_contiguous());
    let (gs, bs) = (f32s(&gamma), f32s(&beta));
    assert!(
        gs.len() == c && bs.len() == c,
        "batch_norm_train: {c} channels but {} scales and {} shifts",
        gs.len(),
        bs.len()
    );
    let moments: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ci| channel_moments((0..n).map(|ni| &xs[(ni * c + ci) * plane..][..plane])))
        .collect();
    let norms: Vec<ChannelNorm> = moments
        .iter()
        .zip(gs.iter().zip(bs))
        .map(|(&(mean, var), (&gamma, &beta))| ChannelNorm {
            mean,
            inv_std: 1.0 / (var as f64 + epsilon).sqrt() as f32,
            gamma,
            beta,
            relu6,
        })
        .collect();
    let (out, _) = written_in_chunks(
        n * c * plane,
        (plane, (4096 / plane.max(1)).max(1)),
        || (),
        |_, i, o| batch_norm_plane(&norms[i % c], &xs[i * plane..][..plane], o),
    );
    let variance = moments.iter().map(|m| m.1).collect();
    (tensor(out, [n, c, h, w]), norms, variance)
}

/// A buffer of `len` values written chunk by chunk on rayon's threads, as
/// `vec![0.0; len]` then `par_chunks_mut(chunk).with_min_len(min)` would:
/// `f(scratch, k, values)` gets the `k`-th chunk (the last may be shorter),
/// zeroed, with a `scratch` from `init` per task, and its results come
/// back in chunk order.
///
/// Why not that: the buffer would be zeroed (or its fresh pages faulted
/// in) on the thread that calls the layer, megabytes at a time while the
/// others wait, about a tenth of a training step at alpha 1.0 on two
/// threads, and then read from memory again by the kernels. Here each chunk
/// is zeroed by the thread that fills it, just before, while it is in cache.
fn written_in_chunks<S, T: Send>(
    len: usize,
    (chunk, min): (usize, usize),
    init: impl Fn() -> S + Sync + Send,
    f: impl Fn(&mut S, usize, &mut [f32]) -> T + Sync + Send,
) -> (Vec<f32>, Vec<T>) {
    let mut values: Vec<f32> = Vec::with_capacity(len);
    let results = values.spare_capacity_mut()[..len]
        .par_chunks_mut(chunk.max(1))
        .with_min_len(min.max(1))
        .enumerate()
        .map_init(init, |scratch, (k, part)| {
            part.fill(MaybeUninit::new(0.0));
            // SAFETY: every element of `part` was initialised by the line
            // above, and `MaybeUninit<f32>` has the layout of `f32`, so the
            // slice is a valid `&mut [f32]` over the same exclusively
            // borrowed memory, for as long as that borrow.
            let part = unsafe { &mut *(part as *mut [MaybeUninit<f32>] as *mut [f32]) };
            f(scratch, k, part)
        })
        .collect();
    // SAFETY: the chunks cover the first `len` elements of the capacity
    // (`len` was reserved above), and each chunk was initialised in full
    // before its `f` ran; were any task to panic, the panic would leave
    // this function before this line, with the length still 0.
    unsafe { values.set_len(len) };
    (values, results)
}

/// The mean and biased variance tensors of the channels' statistics.
fn norm_stats(norms: &[ChannelNorm], variance: Vec<f32>) -> (FlexTensor, FlexTensor) {
    let mean = norms.iter().map(|n| n.mean).collect::<Vec<_>>();
    let c = norms.len();
    (
        FlexTensor::from_data(TensorData::new(mean, [c])),
        FlexTensor::from_data(TensorData::new(variance, [c])),
    )
}

impl<C: CheckpointStrategy> TrainingOps for Autodiff<Flex, C> {
    fn conv3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
    ) -> FloatTensor<Self> {
        tracked_pair::<C, _>(Conv3x3Backward { stride }, x, weight, |x, w| {
            Flex::conv3x3(x, w, stride)
        })
    }

    fn pointwise(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        tracked_pair::<C, _>(PointwiseBackward, x, weight, Flex::pointwise)
    }

    fn depthwise3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
    ) -> FloatTensor<Self> {
        tracked_pair::<C, _>(DepthwiseBackward { stride }, x, weight, |x, w| {
            Flex::depthwise3x3(x, w, stride)
        })
    }

    fn batch_norm_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        relu6: bool,
    ) -> NormTrain<Self> {
        let (out, norms, variance) = norm_forward(
            x.primitive(),
            gamma.primitive(),
            beta.primitive(),
            epsilon,
            relu6,
        );
        let (mean, variance) = norm_stats(&norms, variance);
        let output = match NormBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                prep.finish((x_state, norms), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        // The statistics carry no gradient (burn's batch norm detaches them too).
        let untracked = |t: FlexTensor| FloatTensor::<Self>::new(t);
        NormTrain {
            output,
            mean: untracked(mean),
            variance: untracked(variance),
        }
    }
}

/// The backward step of [`TrainingOps::batch_norm_train`] on Flex: each
/// channel's two gradient sums over the batch (which are also the shift's
/// and the scale's gradients), then the input gradient plane by plane.
#[derive(Debug)]
struct NormBackward;

impl Backward<Flex, 3> for NormBackward {
    type State = (NodeId, Vec<ChannelNorm>);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        // The output gradient's buffer becomes the input gradient.
        let mut gx = owned(grads.consume::<Flex>(&ops.node));
        let (x_state, norms) = ops.state;
        let x: FlexTensor = checkpointer.retrieve_node_output(x_state);
        let x = x.to_contiguous();
        let [n, c, h, w] = dims4(&x.shape(), "input");
        let plane = h * w;
        let xs = f32s(&x);
        // The output gradient passed through the activation and each
        // plane's two sums over it, in one pass while the plane is in
        // cache; each channel's sums over its planes in image order; then
        // the input gradient, all in place.
        let chunk = (4096 / plane.max(1)).max(1);
        let gxs = gx.storage_mut::<f32>();
        let plane_sums: Vec<[f64; 2]> = gxs
            .par_chunks_mut(plane.max(1))
            .with_min_len(chunk)
            .enumerate()
            .map(|(i, o)| {
                let (norm, x) = (&norms[i % c], &xs[i * plane..][..plane]);
                batch_norm_plane_pass(norm, x, o);
                let mut acc = [0.0f64; 2];
                batch_norm_plane_sums(norm, x, o, &mut acc);
                acc
            })
            .collect();
        let sums: Vec<[f64; 2]> = (0..c)
            .map(|ci| {
                (0..n).fold([0.0f64; 2], |acc, ni| {
                    let s = plane_sums.get(ni * c + ci).unwrap_or(&[0.0; 2]);
                    [acc[0] + s[0], acc[1] + s[1]]
                })
            })
            .collect();
        if let Some(node) = node_x {
            gxs.par_chunks_mut(plane.max(1))
                .with_min_len(chunk)
                .enumerate()
                .for_each(|(i, o)| {
                    let at = i * plane;
                    batch_norm_plane_x_grad(
                        &norms[i % c],
                        &sums[i % c],
                        n * plane,
                        &xs[at..][..plane],
                        o,
                    )
                });
            grads.register::<Flex>(node.id, gx);
        }
        let per_channel = |k: usize| {
            let v: Vec<f32> = sums.iter().map(|s| s[k] as f32).collect();
            FlexTensor::from_data(TensorData::new(v, [c]))
        };
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, per_channel(1));
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, per_channel(0));
        }
    }
}

/// The gradients of [`depthwise3x3`] on Flex: the kernel gradient channel
/// by channel (summed over the batch), then the input gradient plane by
/// plane, at stride 1 in place in the output gradient.
#[derive(Debug)]
struct DepthwiseBackward {
    stride: usize,
}

impl PairGradients for DepthwiseBackward {
    fn gradients(
        &self,
        gout: FlexTensor,
        [x, weight]: [&FlexTensor; 2],
        [want_x, want_w]: [bool; 2],
    ) -> [Option<FlexTensor>; 2] {
        let p = Planes::new(&x.shape(), &weight.shape(), self.stride);
        // The kernel gradient first: at stride 1 the input gradient then
        // overwrites the output gradient.
        let gw = want_w.then(|| {
            let (xs, gs) = (f32s(x), f32s(&gout));
            let gw: Vec<f32> = (0..p.c)
                .into_par_iter()
                .map_init(PlaneScratch::default, |scratch, c| {
                    let mut acc = [0.0f32; 9];
                    for n in 0..p.n {
                        let i = n * p.c + c;
                        let (x, g) = (p.input(xs, i), p.output(gs, i));
                        depthwise_plane_w_grad(&p.g, x, g, &mut acc, scratch);
                    }
                    acc
                })
                .flatten_iter()
                .collect();
            tensor(gw, [p.c, 1, 3, 3])
        });
        let gx = want_x.then(|| {
            let kernels = kernels(weight, p.c);
            if self.stride == 1 {
                let mut gx = owned(gout);
                gx.storage_mut::<f32>()
                    .par_chunks_mut(p.in_len().max(1))
                    .with_min_len(p.min_planes())
                    .enumerate()
                    .for_each_init(PlaneScratch::default, |scratch, (i, plane)| {
                        depthwise_plane_x_grad_in_place(&p.g, &kernels[i % p.c], plane, scratch)
                    });
                return gx;
            }
            let gs = f32s(&gout);
            let (gx, _) = written_in_chunks(
                p.n * p.c * p.in_len(),
                (p.in_len(), p.min_planes()),
                PlaneScratch::default,
                |scratch, i, gx| {
                    let k = &kernels[i % p.c];
                    depthwise_plane_x_grad(&p.g, k, p.output(gs, i), gx, scratch)
                },
            );
            tensor(gx, [p.n, p.c, p.g.h, p.g.w])
        });
        [gx, gw]
    }
}

/// The gradients of [`conv3x3`] on Flex: each image's input gradient
/// and weight gradient in parallel, the weight gradients then summed over
/// the batch in image order (so the sum does not depend on the threads).
#[derive(Debug)]
struct Conv3x3Backward {
    stride: usize,
}

impl PairGradients for Conv3x3Backward {
    fn gradients(
        &self,
        gout: FlexTensor,
        [x, weight]: [&FlexTensor; 2],
        [want_x, want_w]: [bool; 2],
    ) -> [Option<FlexTensor>; 2] {
        let (n, s) = full_shape(&x.shape(), &weight.shape(), self.stride);
        let (xs, ws, gs) = (f32s(x), f32s(weight), f32s(&gout));
        let (plane_in, plane_out) = (s.cin * s.h * s.w, s.cout * s.out_plane());
        // Each image's input gradient goes straight into its plane of the
        // batch's; its weight gradient comes back to be summed in image order.
        let one = |i: usize, gx: Option<&mut [f32]>| {
            let xp = conv3x3::pad(&s, &xs[i * plane_in..][..plane_in]);
            let mut gw = vec![0.0f32; if want_w { s.weight_len() } else { 0 }];
            conv3x3::gradients(
                &s,
                &xp,
                ws,
                &gs[i * plane_out..][..plane_out],
                gx,
                want_w.then_some(&mut gw[..]),
            );
            gw
        };
        let (gx, gw) = by_parts(
            n,
            (n * plane_in, plane_in),
            want_x,
            want_w.then_some(s.weight_len()),
            one,
        );
        [
            gx.map(|gx| tensor(gx, [n, s.cin, s.h, s.w])),
            gw.map(|gw| tensor(gw, [s.cout, s.cin, 3, 3])),
        ]
    }
}

/// `forward(x, weight)` on Flex, recorded on the autodiff graph with
/// `step`'s gradients as its backward step ([`PairBackward`]), both inputs
/// saved.
fn tracked_pair<C: CheckpointStrategy, K: PairGradients>(
    step: K,
    x: FloatTensor<Autodiff<Flex, C>>,
    weight: FloatTensor<Autodiff<Flex, C>>,
    forward: impl FnOnce(FlexTensor, FlexTensor) -> FlexTensor,
) -> FloatTensor<Autodiff<Flex, C>> {
    match PairBackward(step)
        .prepare::<C>([x.node(), weight.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(mut prep) => {
            let x_state = prep.checkpoint(&x);
            let w_state = prep.checkpoint(&weight);
            let out = forward(x.into_primitive(), weight.into_primitive());
            prep.finish((x_state, w_state), out)
        }
        OpsKind::UnTracked(prep) => {
            prep.finish(forward(x.into_primitive(), weight.into_primitive()))
        }
    }
}

/// The gradients of a two-input operation (`x` and a weight) on Flex.
trait PairGradients: std::fmt::Debug + Send + 'static {
    /// From the upstream gradient (the step's own, to reuse in place if it
    /// likes) and the two saved inputs, all contiguous: the input gradient
    /// and the weight gradient, each only where `want` asks for it.
    fn gradients(
        &self,
        gout: FlexTensor,
        inputs: [&FlexTensor; 2],
        want: [bool; 2],
    ) -> [Option<FlexTensor>; 2];
}

/// The backward step of a two-input operation recorded by
/// [`tracked_pair`]: the saved inputs retrieved, its [`PairGradients`]
/// computed where the graph asks, and registered.
#[derive(Debug)]
struct PairBackward<K>(K);

impl<K: PairGradients> Backward<Flex, 2> for PairBackward<K> {
    type State = (NodeId, NodeId);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let gout = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x_state, w_state) = ops.state;
        let x: FlexTensor = checkpointer.retrieve_node_output(x_state);
        let weight: FlexTensor = checkpointer.retrieve_node_output(w_state);
        let (x, weight) = (x.to_contiguous(), weight.to_contiguous());
        let want = ops.parents.each_ref().map(Option::is_some);
        let got = self.0.gradients(gout, [&x, &weight], want);
        for (node, g) in ops.parents.into_iter().zip(got) {
            if let (Some(node), Some(g)) = (node, g) {
                grads.register::<Flex>(node.id, g);
            }
        }
    }
}

/// A backward step in `parts` independent parts on rayon's threads:
/// `part(k, gx)` fills part `k`'s run of the `x_len`-long input gradient
/// (`chunk` values, the last part's may be shorter; given only if
/// `want_x`) and
/// returns its share of the weight gradient (`w_len` values, if asked),
/// the shares then summed in part order, so the sum does not depend on the
/// threads. Gives the input gradient and the weight gradient, each where
/// asked.
fn by_parts(
    parts: usize,
    (x_len, chunk): (usize, usize),
    want_x: bool,
    w_len: Option<usize>,
    part: impl Fn(usize, Option<&mut [f32]>) -> Vec<f32> + Sync,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let (gx, shares) = if want_x && x_len > 0 {
        written_in_chunks(x_len, (chunk, 1), || (), |_, k, gx| part(k, Some(gx)))
    } else {
        let shares = (0..parts).into_par_iter().map(|k| part(k, None)).collect();
        (Vec::new(), shares)
    };
    let gw = w_len.map(|len| {
        let mut gw = vec![0.0f32; len];
        for share in &shares {
            gw.iter_mut().zip(share).for_each(|(a, b)| *a += b);
        }
        gw
    });
    (want_x.then_some(gx), gw)
}

/// The gradients of [`pointwise`] on Flex, group by group of images
/// (as the forward pass groups them): the group's input gradient
/// `W^T dY` straight into its images, and its share of the weight
/// gradient `dY X^T`, the shares then summed in group order, so the sum
/// does not depend on the threads.
#[derive(Debug)]
struct PointwiseBackward;

impl PairGradients for PointwiseBackward {
    fn gradients(
        &self,
        gout: FlexTensor,
        [x, weight]: [&FlexTensor; 2],
        [want_x, want_w]: [bool; 2],
    ) -> [Option<FlexTensor>; 2] {
        let p = PointwiseShape::new(&x.shape(), &weight.shape());
        let (xs, ws, gs) = (f32s(x), f32s(weight), f32s(&gout));
        // One group's input gradient (into `gx`, its images' part of the
        // batch's) and weight-gradient share.
        let one = |k: usize, gx: Option<&mut [f32]>| {
            let images = p.images(k);
            let cols = images.len() * p.hw;
            let gyg = gather(gs, p.cout, p.hw, images.clone());
            if let Some(gx) = gx {
                into_gathered(gx, p.cin, p.hw, images.len(), |gxg| {
                    product_rows((p.cin, cols, p.cout), (ws, 1, p.cin), (&gyg, cols, 1), gxg)
                });
            }
            let mut gw = vec![0.0f32; if want_w { p.cout * p.cin } else { 0 }];
            if want_w {
                let xg = gather(xs, p.cin, p.hw, images);
                product_rows(
                    (p.cout, p.cin, cols),
                    (&gyg, cols, 1),
                    (&xg, 1, cols),
                    &mut gw,
                );
            }
            gw
        };
        let groups = if p.n * p.hw == 0 {
            0
        } else {
            p.n.div_ceil(p.group())
        };
        let (gx, gw) = by_parts(
            groups,
            (p.n * p.cin * p.hw, p.group() * p.cin * p.hw),
            want_x,
            want_w.then_some(p.cout * p.cin),
            one,
        );
        [
            gx.map(|gx| tensor(gx, [p.n, p.cin, p.h, p.w])),
            gw.map(|gw| tensor(gw, [p.cout, p.cin, 1, 1])),
        ]
    }
}

/// Columns a [`pointwise`] product aims for: its images are gathered
/// until their maps hold this many cells (one image where a map holds
/// more). Fixed, not taken from the thread count, so the grouping, and
/// with it every sum, is the same on any machine.
pub const PRODUCT_COLUMNS: usize = 1024;

/// Groups a [`pointwise`] batch is split into at least (where it has that
/// many images), so that the deep layers' small maps, whose whole batch
/// fits one product, still spread their gathering over the threads.
pub const PRODUCT_GROUPS: usize = 4;

/// Output rows of one task of [`product_rows`].
const PRODUCT_ROWS: usize = 64;

/// The shape of one [`pointwise`] call.
struct PointwiseShape {
    n: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    hw: usize,
}

impl PointwiseShape {
    fn new(x: &Shape, weight: &Shape) -> Self {
        let [n, cin, h, w] = dims4(x, "input");
        let [cout, wcin, kh, kw] = dims4(weight, "weight");
        assert!(
            wcin == cin && kh == 1 && kw == 1,
            "pointwise: weight {weight:?} does not fit input {x:?}"
        );
        Self {
            n,
            cin,
            cout,
            h,
            w,
            hw: h * w,
        }
    }

    /// Images per product ([`PRODUCT_COLUMNS`]).
    fn group(&self) -> usize {
        PRODUCT_COLUMNS
            .div_ceil(self.hw.max(1))
            .clamp(1, (self.n / PRODUCT_GROUPS).max(1))
    }

    /// The images of group `k`.
    fn images(&self, k: usize) -> Range<usize> {
        let g = self.group();
        k * g..((k + 1) * g).min(self.n)
    }
}

/// The `c` channel planes (`hw` values each) of `images` of a
/// `[n, c, hw]` batch as one `[c, images * hw]` matrix: each channel's
/// planes side by side. One image needs no copy.
fn gather(xs: &[f32], c: usize, hw: usize, images: Range<usize>) -> Cow<'_, [f32]> {
    if images.len() == 1 {
        return Cow::Borrowed(&xs[images.start * c * hw..][..c * hw]);
    }
    // Appended channel by channel, so the matrix is never zeroed first.
    let mut out = Vec::with_capacity(c * images.len() * hw);
    for ci in 0..c {
        for i in images.clone() {
            out.extend_from_slice(&xs[(i * c + ci) * hw..][..hw]);
        }
    }
    Cow::Owned(out)
}

/// Runs `f` on a `[c, g * hw]` matrix and leaves it in `dst`, the
/// `[g, c, hw]` part of a batch that [`gather`] reads: `dst` itself where
/// `g` is 1, otherwise a gathered copy, put back in place.
fn into_gathered(dst: &mut [f32], c: usize, hw: usize, g: usize, f: impl FnOnce(&mut [f32])) {
    if g == 1 {
        return f(dst);
    }
    let mut m = vec![0.0f32; c * g * hw];
    f(&mut m);
    for j in 0..g {
        for ci in 0..c {
            dst[(j * c + ci) * hw..][..hw].copy_from_slice(&m[(ci * g + j) * hw..][..hw]);
        }
    }
}

/// `c = a b`, with `c` row-major `m x n` (overwritten) and `a`, `b` given
/// as (slice, row stride, column stride), in blocks of [`PRODUCT_ROWS`]
/// rows on rayon's threads. Each value is one product's sum, so the
/// blocks do not change it.
fn product_rows(
    (m, n, k): (usize, usize, usize),
    (a, ars, acs): (&[f32], usize, usize),
    b: (&[f32], usize, usize),
    c: &mut [f32],
) {
    if m * n == 0 {
        return;
    }
    c[..m * n]
        .par_chunks_mut(PRODUCT_ROWS * n)
        .enumerate()
        .for_each(|(blk, rows)| {
            let r0 = blk * PRODUCT_ROWS;
            matmul_strided(
                (rows.len() / n, n, k),
                (&a[r0 * ars..], ars, acs),
                b,
                (rows, n, 1),
                false,
            )
        });
}

/// The batch size and per-image shape of one [`conv3x3`] call.
fn full_shape(x: &Shape, weight: &Shape, stride: usize) -> (usize, Conv3x3) {
    let [n, cin, h, w] = dims4(x, "input");
    let [cout, wcin, kh, kw] = dims4(weight, "weight");
    assert!(
        wcin == cin && kh == 3 && kw == 3,
        "conv3x3: weight {weight:?} does not fit input {x:?}"
    );
    assert!(stride >= 1, "conv3x3: stride 0");
    (
        n,
        Conv3x3 {
            cin,
            cout,
            h,
            w,
            stride,
        },
    )
}

/// The plane layout of one depthwise call.
struct Planes {
    n: usize,
    c: usize,
    g: Geometry,
}

impl Planes {
    fn new(x: &Shape, weight: &Shape, stride: usize) -> Self {
        let [n, c, h, w] = dims4(x, "input");
        let [wc, one, kh, kw] = dims4(weight, "weight");
        assert!(
            wc == c && one == 1 && kh == 3 && kw == 3,
            "depthwise3x3: weight {weight:?} does not fit input {x:?}"
        );
        assert!(stride >= 1, "depthwise3x3: stride 0");
        Self {
            n,
            c,
            g: Geometry::same(h, w, stride),
        }
    }

    fn in_len(&self) -> usize {
        self.g.h * self.g.w
    }

    fn out_len(&self) -> usize {
        self.g.oh * self.g.ow
    }

    /// Planes per rayon task: about 4,096 output values, so the small maps
    /// of the deep layers are not split into tasks of a few values.
    fn min_planes(&self) -> usize {
        (4096 / self.out_len().max(1)).max(1)
    }

    fn input<'a>(&self, xs: &'a [f32], plane: usize) -> &'a [f32] {
        &xs[plane * self.in_len()..][..self.in_len()]
    }

    fn output<'a>(&self, gs: &'a [f32], plane: usize) -> &'a [f32] {
        &gs[plane * self.out_len()..][..self.out_len()]
    }
}

fn dims4(s: &Shape, what: &str) -> [usize; 4] {
    let d: Vec<usize> = s.iter().copied().collect();
    d.try_into().unwrap_or_else(|d: Vec<usize>| {
        panic!("depthwise3x3: {what} has {} dimensions, not 4", d.len())
    })
}

/// `t` as a contiguous tensor of its own, to be written in place: `t`
/// itself where it is contiguous and held nowhere else (a gradient the
/// graph hands over), otherwise a copy.
fn owned(t: FlexTensor) -> FlexTensor {
    FlexTensor::from_data(t.into_data())
}

/// The values of a contiguous f32 tensor.
fn f32s(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>()
        .expect("depthwise3x3 runs on contiguous f32 tensors (the model's dtype)")
}

/// The `[c, 1, 3, 3]` weight as one 3 x 3 kernel per channel.
fn kernels(weight: &FlexTensor, c: usize) -> Vec<[f32; 9]> {
    let w = weight.to_contiguous();
    let ws = f32s(&w);
    (0..c)
        .map(|i| std::array::from_fn(|t| ws[i * 9 + t]))
        .collect()
}

fn tensor(values: Vec<f32>, shape: [usize; 4]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Distribution;

    fn close(a: Tensor<4>, b: Tensor<4>, what: &str) {
        let (a, b) = (
            a.into_data().try_to_vec::<f32>().unwrap(),
            b.into_data().try_to_vec::<f32>().unwrap(),
        );
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-4 * scale,
                "{what}[{i}]: {x} against burn's {y}"
            );
        }
    }

    /// Runs `theirs` (burn's layer) and `ours` on copies of `x0` and holds
    /// our output and input gradient to burn's under one random upstream
    /// gradient; returns both backward passes (burn's first), for the
    /// caller's parameter gradients.
    fn matches_burns_on_input(
        x0: Tensor<4>,
        theirs: impl FnOnce(Tensor<4>) -> Tensor<4>,
        ours: impl FnOnce(Tensor<4>) -> Tensor<4>,
        what: &str,
    ) -> (burn::tensor::Gradients, burn::tensor::Gradients) {
        let x_ref = x0.clone().detach().require_grad();
        let x_ours = x0.detach().require_grad();
        let want = theirs(x_ref.clone());
        let got = ours(x_ours.clone());
        close(got.clone(), want.clone(), &format!("{what} forward"));
        let upstream =
            Tensor::<4>::random(want.shape(), Distribution::Normal(0.0, 1.0), &want.device());
        let g_ref = (want * upstream.clone()).sum().backward();
        let g_ours = (got * upstream).sum().backward();
        close(
            x_ours.grad(&g_ours).unwrap(),
            x_ref.grad(&g_ref).unwrap(),
            &format!("{what} input gradient"),
        );
        (g_ref, g_ours)
    }

    /// Holds `ours(x, weight)` to burn's `conv` on a random input of
    /// `shape`: the forward pass, and the input and weight gradients under
    /// a random upstream gradient.
    fn matches_burns(
        conv: &burn::nn::conv::Conv2d,
        shape: [usize; 4],
        ours: impl Fn(Tensor<4>, Tensor<4>) -> Tensor<4>,
        what: &str,
    ) {
        let device = conv.weight.val().device();
        let x0 = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &device);
        let w_ours = conv.weight.val().detach().require_grad();
        let (g_ref, g_ours) =
            matches_burns_on_input(x0, |x| conv.forward(x), |x| ours(x, w_ours.clone()), what);
        close(
            w_ours.grad(&g_ours).unwrap(),
            conv.weight.val().grad(&g_ref).unwrap(),
            &format!("{what} weight gradient"),
        );
    }

    /// Forward pass, input gradient and weight gradient equal burn's own
    /// grouped `Conv2d` ("same" padding) on random shapes at strides 1 and 2,
    /// odd and even sizes, under a random upstream gradient.
    #[test]
    fn forward_and_gradients_equal_burns_grouped_convolution() {
        let device = Device::flex().autodiff();
        for (i, &(n, c, h, w)) in [
            (1, 1, 1, 1),
            (2, 3, 5, 5),
            (3, 4, 8, 6),
            (2, 16, 11, 9),
            (4, 8, 40, 40),
        ]
        .iter()
        .enumerate()
        {
            for stride in [1, 2] {
                let what = format!("case {i} stride {stride}");
                let conv = Conv2dConfig::new([c, c], [3, 3])
                    .with_stride([stride, stride])
                    .with_groups(c)
                    .with_padding(PaddingConfig2d::Same)
                    .with_bias(false)
                    .init(&device);
                matches_burns(
                    &conv,
                    [n, c, h, w],
                    |x, w| depthwise3x3(x, w, stride),
                    &what,
                );
            }
        }
    }

    /// The full 3 x 3 layer equals burn's `Conv2d` with "same" padding
    /// (at stride 1, one cell all round, as the dense matcher configures
    /// it), values and both gradients, on random shapes (one row, one
    /// column, more and fewer outputs than inputs, odd and even sizes) at
    /// strides 1 and 2.
    #[test]
    fn full_conv3x3_equals_burns_convolution() {
        let device = Device::flex().autodiff();
        for &(n, cin, cout, h, w) in &[
            (1, 1, 1, 1, 1),
            (2, 3, 5, 7, 6),
            (3, 4, 2, 1, 9),
            (2, 24, 16, 13, 11),
            (2, 3, 16, 10, 8),
        ] {
            for stride in [1, 2] {
                let what = format!("{n} x {cin} -> {cout}, {h} x {w}, stride {stride}");
                let padding = if stride == 1 {
                    PaddingConfig2d::Explicit(1, 1, 1, 1)
                } else {
                    PaddingConfig2d::Same
                };
                let conv = Conv2dConfig::new([cin, cout], [3, 3])
                    .with_stride([stride, stride])
                    .with_padding(padding)
                    .with_bias(false)
                    .init(&device);
                let ours = |x, w| conv3x3(x, w, stride);
                matches_burns(&conv, [n, cin, h, w], ours, &what);
            }
        }
    }

    /// The matrix-product form of a 1 x 1 layer equals burn's convolution,
    /// values and both gradients: one image, images that each fill a
    /// product, images gathered into groups (a last, smaller group too),
    /// and more output rows than one block.
    #[test]
    fn pointwise_equals_burns_one_by_one_convolution() {
        let device = Device::flex().autodiff();
        for &(n, cin, cout, h, w) in &[
            (1, 1, 1, 1, 1),
            (3, 5, 7, 4, 6),
            (2, 16, 24, 10, 10),
            (3, 4, 6, 40, 30),
            (7, 12, 70, 15, 20),
            (40, 9, 130, 3, 3),
        ] {
            let conv = Conv2dConfig::new([cin, cout], [1, 1])
                .with_bias(false)
                .init(&device);
            let what = format!("pointwise {n} x {cin} -> {cout}, {h} x {w}");
            matches_burns(&conv, [n, cin, h, w], pointwise, &what);
        }
    }

    /// A 1 x 1 layer's output and both gradients are the same bits on one
    /// thread and on three: the products' grouping and blocks do not
    /// depend on the thread count.
    #[test]
    fn pointwise_is_the_same_on_any_thread_count() {
        let device = Device::flex().autodiff();
        let x0 = Tensor::<4>::random([9, 12, 11, 13], Distribution::Normal(0.0, 1.0), &device);
        let w0 = Tensor::<4>::random([100, 12, 1, 1], Distribution::Normal(0.0, 1.0), &device);
        let up = Tensor::<4>::random([9, 100, 11, 13], Distribution::Normal(0.0, 1.0), &device);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let (x, w) = (x0.clone().require_grad(), w0.clone().require_grad());
                let y = pointwise(x.clone(), w.clone());
                let g = (y.clone() * up.clone()).sum().backward();
                [y, x.grad(&g).unwrap(), w.grad(&g).unwrap()]
                    .map(|t| t.into_data().try_to_vec::<f32>().unwrap())
            })
        };
        assert_eq!(run(1), run(3));
    }

    /// Batch norm with and without ReLU6 equals burn's `BatchNorm` (then
    /// the model's ReLU6) in training: the output, the gradients of the
    /// input, scale and shift, and the running statistics after the step.
    #[test]
    fn batch_norm_equals_burns_in_training() {
        use burn::nn::BatchNormConfig;
        let device = Device::flex().autodiff();
        for &(n, c, h, w) in &[(1, 1, 1, 2), (2, 3, 5, 4), (4, 16, 10, 10)] {
            for relu6 in [false, true] {
                let what = format!("{n}x{c}x{h}x{w} relu6 {relu6}");
                let make = || {
                    let bn = BatchNormConfig::new(c)
                        .with_momentum(0.1)
                        .with_epsilon(1e-3)
                        .init(&device);
                    let gamma = Tensor::<1>::random([c], Distribution::Uniform(0.5, 2.0), &device);
                    let beta = Tensor::<1>::random([c], Distribution::Uniform(-1.0, 3.0), &device);
                    (bn, gamma, beta)
                };
                let (mut ours, gamma, beta) = make();
                let (mut theirs, _, _) = make();
                for bn in [&mut ours, &mut theirs] {
                    bn.gamma = burn::module::Param::from_tensor(gamma.clone().detach());
                    bn.beta = burn::module::Param::from_tensor(beta.clone().detach());
                }
                let x0 = Tensor::<4>::random([n, c, h, w], Distribution::Normal(1.0, 2.0), &device);
                let (g_ref, g_ours) = matches_burns_on_input(
                    x0,
                    |x| {
                        let y = theirs.forward(x);
                        if relu6 { crate::mobilenet::relu6(y) } else { y }
                    },
                    |x| batch_norm_train(&ours, x, relu6),
                    &what,
                );
                let as4 = |t: Tensor<1>| t.reshape([1, c, 1, 1]);
                close(
                    as4(ours.gamma.val().grad(&g_ours).unwrap()),
                    as4(theirs.gamma.val().grad(&g_ref).unwrap()),
                    &format!("{what} scale gradient"),
                );
                close(
                    as4(ours.beta.val().grad(&g_ours).unwrap()),
                    as4(theirs.beta.val().grad(&g_ref).unwrap()),
                    &format!("{what} shift gradient"),
                );
                close(
                    as4(ours.running_mean.value().inner()),
                    as4(theirs.running_mean.value().inner()),
                    &format!("{what} running mean"),
                );
                close(
                    as4(ours.running_var.value().inner()),
                    as4(theirs.running_var.value().inner()),
                    &format!("{what} running variance"),
                );
            }
        }
    }

    #[test]
    fn it_runs_on_flex_with_and_without_autodiff() {
        assert!(runs_here(&Device::flex()));
        assert!(runs_here(&Device::flex().autodiff()));
        let x = Tensor::<4>::ones([1, 2, 4, 4], &Device::flex());
        let w = Tensor::<4>::ones([2, 1, 3, 3], &Device::flex());
        let y = depthwise3x3(x, w, 2)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        // 4 x 4 at stride 2: 2 x 2 out, padding 0 before and 1 after, so the
        // first output sees 9 ones, the last 4.
        assert_eq!(&y[..4], &[9.0, 6.0, 6.0, 4.0]);
    }
}
