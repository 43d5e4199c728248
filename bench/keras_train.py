"""Training throughput of the same Siamese network in Keras on TensorFlow
(CPU): symconv input layer, MobileNetV2 (include_top=False, weights=None,
avg pooling), separate branches, Euclidean distance, WMSE, Adam, batch 32,
80 x 80. Prints Markdown table rows like the marsloc bench.

Usage: keras_train.py STEPS THREADS
"""
import os
import sys
import time

steps = int(sys.argv[1]) if len(sys.argv) > 1 else 8
threads = int(sys.argv[2]) if len(sys.argv) > 2 else 2
os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
import numpy as np
import tensorflow as tf

tf.config.threading.set_intra_op_parallelism_threads(threads)
tf.config.threading.set_inter_op_parallelism_threads(threads)
keras = tf.keras
from symconv_keras import SymConv  # noqa: E402


def branch(alpha, name):
    inp = keras.Input((80, 80, 1))
    x = SymConv()(inp)
    x = keras.applications.MobileNetV2(input_shape=(80, 80, 3), alpha=alpha, include_top=False,
                                        weights=None, pooling="avg", name=f"mnv2_{name}")(x)
    return keras.Model(inp, x, name=name)


def wmse(scale):
    def loss(t, p):
        w = lambda d: 1.0 - tf.tanh(d / scale)
        return tf.reduce_mean((w(p) + w(t)) / 2.0 * tf.square(p - t))
    return loss


rng = np.random.default_rng(1)
local = rng.normal(size=(32, 80, 80, 1)).astype("float32")
local[:, ::7, ::5] = np.nan
glob = rng.normal(size=(32, 80, 80, 1)).astype("float32")
dist = rng.uniform(0, 40, size=(32, 1)).astype("float32")
for alpha in [0.35, 1.0]:
    l_in, g_in = keras.Input((80, 80, 1)), keras.Input((80, 80, 1))
    el, eg = branch(alpha, "local")(l_in), branch(alpha, "global")(g_in)
    d = keras.layers.Lambda(lambda e: tf.sqrt(tf.maximum(tf.reduce_sum(tf.square(e[0] - e[1]), 1, keepdims=True), 1e-7)))([el, eg])
    model = keras.Model([l_in, g_in], d)
    model.compile(optimizer=keras.optimizers.Adam(1e-3), loss=wmse(15.0))
    model.train_on_batch([local, glob], dist)  # warm-up: graph tracing
    model.train_on_batch([local, glob], dist)
    t0 = time.perf_counter()
    for _ in range(steps):
        model.train_on_batch([local, glob], dist)
    secs = time.perf_counter() - t0
    print(f"| Keras {keras.__version__} / TF {tf.__version__}, alpha {alpha} | {threads} | 32 | "
          f"{steps * 32 / secs:.1f} | {1e3 * secs / steps:.0f} |")
