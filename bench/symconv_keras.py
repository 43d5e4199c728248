"""The symconv input layer in Keras, as marsloc computes it: shared by the
Keras training benchmark and the TensorFlow Lite inference benchmark."""
import numpy as np
import tensorflow as tf

keras = tf.keras
SOBEL = np.array([[1, 0, -1, 2], [1, 2, 1, 0], [2, 1, 0, 1]], dtype="float32")


class SymConv(keras.layers.Layer):
    """Skew-centrosymmetric partial convolution, as marsloc computes it."""

    def build(self, shape):
        self.coef = self.add_weight(shape=(4, 3), initializer=keras.initializers.Constant(SOBEL.T))

    def call(self, x):
        nan = tf.math.is_nan(x)
        x0 = tf.where(nan, tf.zeros_like(x), x)
        p = tf.pad(x0, [[0, 0], [1, 1], [1, 1], [0, 0]])
        m = tf.pad(tf.cast(nan, x.dtype), [[0, 0], [1, 1], [1, 1], [0, 0]], constant_values=1.0)
        h, w = x.shape[1], x.shape[2]
        at = lambda r, c: p[:, r:r + h, c:c + w, :]
        d = tf.concat([at(0, 0) - at(2, 2), at(0, 1) - at(2, 1), at(0, 2) - at(2, 0), at(1, 0) - at(1, 2)], -1)
        keep = 1.0 - tf.nn.max_pool2d(m, 3, 1, "VALID")
        return tf.tensordot(d, self.coef, 1) * keep
