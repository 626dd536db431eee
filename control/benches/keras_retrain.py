"""Keras/TensorFlow timing of the same retrain as `cargo bench --bench retrain`, for the ratio
in BENCHMARKS.md: 3 inputs -> 64 ReLU -> 1, Adam(1e-3), MSE, 100 epochs, batch 32,
validation split 0.2, W samples of the quadratic actuator error with N(0, 1) noise.

    python3 -m venv /tmp/tf && /tmp/tf/bin/pip install tensorflow-cpu
    /tmp/tf/bin/python residual_learner_node/benches/keras_retrain.py
"""
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
import numpy as np  # noqa: E402
import keras  # noqa: E402


def samples(n, rng):
    q = rng.uniform(12, 28, n)
    x = np.stack([q, q + rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)], axis=1)
    y = 0.01 * q * q - 3 + rng.normal(0, 1, n)
    return x, y


def model():
    m = keras.Sequential([keras.Input(shape=(3,)), keras.layers.Dense(64, activation="relu"), keras.layers.Dense(1)])
    m.compile(optimizer=keras.optimizers.Adam(1e-3), loss="mse")
    return m


print("| W (samples) | Keras median fit | runs |")
print("|---|---|---|")
rng = np.random.default_rng(1)
for w, runs in [(20, 3), (80, 3), (200, 3), (400, 3), (2000, 3)]:
    x, y = samples(w, rng)
    times = []
    for _ in range(runs):
        m = model()
        t = time.perf_counter()
        m.fit(x, y, epochs=100, batch_size=32, validation_split=0.2, verbose=0)
        times.append(time.perf_counter() - t)
    print(f"| {w} | {sorted(times)[len(times) // 2] * 1e3:.0f} ms | {runs} |")
