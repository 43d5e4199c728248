"""Latency and throughput of one Siamese branch in TensorFlow Lite (XNNPACK),
for comparison with marsloc's onboard engine on the same CPU and input.

The branch is MobileNetV2 (include_top=False, avg pooling) at width
alpha, 80 x 80, behind one of three input layers (KIND):
- symconv: the thesis's skew-centrosymmetric partial convolution, as
  marsloc computes it (four neighbour differences, then a 4 x 3 product);
- symconv-conv: the same function as the fastest graph TFLite runs, one
  3 x 3 convolution with the kernels [[a,b,c],[d,0,-d],[-c,-b,-a]] on the
  map with NaN as 0, times the mask of windows without a NaN (the outputs
  are checked equal to symconv's);
- plain: the raw elevation, NaN as 0, in three channels (marsloc's `raw`). It is converted through a SavedModel
(model.export, then TFLiteConverter.from_saved_model): with Keras 3 the
concrete-function path silently drops the weights. The input is read from
INPUT (raw little-endian f32, 80 x 80 per map, NaN where unseen), the same
file the marsloc bench times.

With ARITH int8 (default f32) the graph is converted with full integer
quantization (tf.lite.Optimize.DEFAULT and a representative dataset of the
input maps: int8 weights and activations, XNNPACK's QS8 path), float in
and out as the engine is; its outputs are checked against the float
model's within 30 % (RMS).

Usage: tflite_branch.py ALPHA KIND INPUT REPEATS BATCH [ARITH]
Prints Markdown rows: | TFLite ... | kind | alpha | batch | median ms | per s |.
"""
import os
import sys
import tempfile
import time

alpha = float(sys.argv[1])
kind = sys.argv[2]
path = sys.argv[3]
repeats = int(sys.argv[4])
batch = int(sys.argv[5])
arith = sys.argv[6] if len(sys.argv) > 6 else "f32"
assert arith in ("f32", "int8"), f"unknown arithmetic {arith}"
assert kind in ("symconv", "symconv-conv", "plain"), f"unknown input kind {kind}"
os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
import numpy as np
import tensorflow as tf

keras = tf.keras
from symconv_keras import SOBEL, SymConv  # noqa: E402


class SymConvAsConv(keras.layers.Layer):
    """symconv as one 3 x 3 convolution with fixed kernels, masked."""

    def build(self, shape):
        a, b, c, d = (SOBEL[:, k] for k in range(4))
        z = np.zeros(3, dtype="float32")
        k = np.array([[a, b, c], [d, z, -d], [-c, -b, -a]], dtype="float32")  # [ky][kx][out]
        self.kernel = tf.constant(k[:, :, None, :])

    def call(self, x):
        nan = tf.math.is_nan(x)
        x0 = tf.where(nan, tf.zeros_like(x), x)
        m = tf.pad(tf.cast(nan, x.dtype), [[0, 0], [1, 1], [1, 1], [0, 0]], constant_values=1.0)
        keep = 1.0 - tf.nn.max_pool2d(m, 3, 1, "VALID")
        return tf.nn.conv2d(x0, self.kernel, 1, "SAME") * keep


class Plain(keras.layers.Layer):
    """The raw elevation, NaN as 0, in three channels."""

    def call(self, x):
        x0 = tf.where(tf.math.is_nan(x), tf.zeros_like(x), x)
        return tf.concat([x0, x0, x0], -1)


def branch(alpha, n):
    inp = keras.Input((80, 80, 1), batch_size=n)
    x = {"symconv": SymConv, "symconv-conv": SymConvAsConv, "plain": Plain}[kind]()(inp)
    net = keras.applications.MobileNetV2(input_shape=(80, 80, 3), alpha=alpha, include_top=False,
                                          weights=None, pooling="avg")
    he_uniform(net)
    return keras.Model(inp, net(x))


def he_uniform(net):
    """Weights as the engine's bench draws them (He-uniform convolutions,
    batch-norm shifts in 0..0.1), so that activations stay of order 1:
    Keras's default start shrinks them to 1e-10 by the pooled output,
    which leaves an int8 graph nothing to represent."""
    rng = np.random.default_rng(1)
    for layer in net.layers:
        if isinstance(layer, keras.layers.BatchNormalization):
            g, b, m, v = layer.get_weights()
            layer.set_weights([g, rng.uniform(0, 0.1, b.shape).astype("float32"), m, v])
        elif layer.get_weights() and hasattr(layer, "kernel"):
            w = layer.get_weights()
            k = w[0]
            fan_in = np.prod(k.shape[:2]) * (1 if isinstance(layer, keras.layers.DepthwiseConv2D) else k.shape[2])
            a = np.sqrt(6.0 / fan_in)
            layer.set_weights([rng.uniform(-a, a, k.shape).astype("float32")] + w[1:])


maps = np.fromfile(path, dtype="<f4").reshape(-1, 80, 80, 1)
x = np.resize(maps, (batch, 80, 80, 1)).astype("float32")
model = branch(alpha, batch)
if kind == "symconv-conv":
    fast, slow = SymConvAsConv(), SymConv()
    assert np.allclose(fast(x).numpy(), slow(x).numpy(), atol=1e-4), "symconv-conv is not symconv"
with tempfile.TemporaryDirectory() as d:
    model.export(d)
    conv = tf.lite.TFLiteConverter.from_saved_model(d)
    if arith == "int8":
        def representative():
            for i in range(0, len(maps), batch if batch > 1 else 1):
                yield [np.resize(maps[i:], (batch, 80, 80, 1)).astype("float32")]

        conv.optimizations = [tf.lite.Optimize.DEFAULT]
        conv.representative_dataset = representative
    tfl = conv.convert()
interp = tf.lite.Interpreter(model_content=tfl, num_threads=1)
inp = interp.get_input_details()[0]["index"]
interp.resize_tensor_input(inp, list(x.shape))
interp.allocate_tensors()
out = interp.get_output_details()[0]["index"]
want = model(x).numpy()
interp.set_tensor(inp, x)
interp.invoke()
got = interp.get_tensor(out)
if arith == "f32":
    assert np.allclose(got, want, rtol=1e-3, atol=1e-4 * np.abs(want).max()), "TFLite lost the weights"
else:
    err = np.sqrt(np.mean((got - want) ** 2) / np.mean(want**2))
    print(f"int8 TFLite: RMS error {err:.3f} of the float model's RMS", file=sys.stderr)
    assert err < 0.3, f"int8 TFLite is {err:.2f} (RMS) off the float model"

times = []
for _ in range(repeats):
    interp.set_tensor(inp, x)
    t0 = time.perf_counter()
    interp.invoke()
    times.append(time.perf_counter() - t0)
ms = float(np.median(times)) * 1e3
label = "XNNPACK int8" if arith == "int8" else "XNNPACK"
print(f"| TFLite {tf.__version__} {label}, 1 thread | {kind} | {alpha} | {batch} | {ms:.3f} | {batch / ms * 1e3:.0f} |")
