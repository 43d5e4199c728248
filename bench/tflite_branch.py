"""Latency and throughput of one Siamese branch in TensorFlow Lite (XNNPACK),
for comparison with marsloc's onboard engine on the same CPU and input.

The branch is the thesis's: symconv input layer (skew-centrosymmetric
partial convolution), MobileNetV2 (include_top=False, avg pooling) at
width alpha, 80 x 80. It is converted through a SavedModel
(model.export, then TFLiteConverter.from_saved_model): with Keras 3 the
concrete-function path silently drops the weights. The input is read from
INPUT (raw little-endian f32, 80 x 80 per map, NaN where unseen), the same
file the marsloc bench times.

Usage: tflite_branch.py ALPHA INPUT REPEATS BATCH
Prints Markdown rows: | TFLite ... | alpha | batch | median ms | per s |.
"""
import os
import sys
import tempfile
import time

alpha = float(sys.argv[1])
path = sys.argv[2]
repeats = int(sys.argv[3])
batch = int(sys.argv[4])
os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
import numpy as np
import tensorflow as tf

keras = tf.keras
from symconv_keras import SymConv  # noqa: E402


def branch(alpha, n):
    inp = keras.Input((80, 80, 1), batch_size=n)
    x = SymConv()(inp)
    x = keras.applications.MobileNetV2(input_shape=(80, 80, 3), alpha=alpha, include_top=False,
                                        weights=None, pooling="avg")(x)
    return keras.Model(inp, x)


maps = np.fromfile(path, dtype="<f4").reshape(-1, 80, 80, 1)
x = np.resize(maps, (batch, 80, 80, 1)).astype("float32")
model = branch(alpha, batch)
with tempfile.TemporaryDirectory() as d:
    model.export(d)
    tfl = tf.lite.TFLiteConverter.from_saved_model(d).convert()
interp = tf.lite.Interpreter(model_content=tfl, num_threads=1)
inp = interp.get_input_details()[0]["index"]
interp.resize_tensor_input(inp, list(x.shape))
interp.allocate_tensors()
out = interp.get_output_details()[0]["index"]
want = model(x).numpy()
interp.set_tensor(inp, x)
interp.invoke()
got = interp.get_tensor(out)
assert np.allclose(got, want, rtol=1e-3, atol=1e-4 * np.abs(want).max()), "TFLite lost the weights"
times = []
for _ in range(repeats):
    interp.set_tensor(inp, x)
    t0 = time.perf_counter()
    interp.invoke()
    times.append(time.perf_counter() - t0)
ms = float(np.median(times)) * 1e3
print(f"| TFLite {tf.__version__} XNNPACK, 1 thread | {alpha} | {batch} | {ms:.3f} | {batch / ms * 1e3:.0f} |")
