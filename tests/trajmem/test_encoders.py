import numpy as np
import pytest

from trajmem.encoders import CoordinateEncoder, FourierEncoder, fingerprint_of
from trajmem.errors import ConfigError, ZeroNormError
from trajmem.keys import normalize

ENCODERS = [FourierEncoder(), CoordinateEncoder(), FourierEncoder(normalization="per_token")]


@pytest.mark.parametrize("enc", ENCODERS, ids=repr)
def test_shapes_dtypes_and_unit_keys(enc, synth_set):
    lat = enc.encode(synth_set.future)
    assert lat.shape == (len(synth_set), 8, enc.latent_dim) and lat.dtype == np.float32
    keys = enc.keys(synth_set.future)
    assert keys.shape == (len(synth_set), 8 * enc.latent_dim) and keys.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(keys.astype(np.float64), axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize("enc", ENCODERS, ids=repr)
def test_standstill_has_finite_unit_key(enc):
    keys = enc.keys(np.zeros((2, 8, 3), np.float32))
    assert np.isfinite(keys).all()
    np.testing.assert_allclose(np.linalg.norm(keys, axis=1), 1.0, atol=1e-6)


def test_fourier_reads_x_y_scaled():
    enc = FourierEncoder()
    assert enc.latent_dim == 32
    traj = np.zeros((1, 8, 3), np.float32)
    traj[0, :, 0] = 128.0  # x = 128 m -> scaled 2 -> sin(2^k pi 2) = 0, cos = 1
    lat = enc.encode(traj)[0, 0]
    # layout per pose: [sin x (8 bands), cos x, sin y, cos y]
    np.testing.assert_allclose(lat[:8], 0.0, atol=1e-5)
    np.testing.assert_allclose(lat[8:16], 1.0, atol=1e-6)
    np.testing.assert_allclose(lat[16:24], 0.0, atol=1e-6)  # y = 0
    np.testing.assert_allclose(lat[24:32], 1.0, atol=1e-6)
    # heading is not read by default
    traj2 = traj.copy()
    traj2[..., 2] = 1.0
    np.testing.assert_array_equal(enc.encode(traj), enc.encode(traj2))


def test_per_token_keys_weigh_tokens_equally():
    enc = CoordinateEncoder(normalization="per_token")
    traj = np.zeros((1, 8, 3), np.float32)
    traj[0, :, 0] = np.arange(1, 9) * 10.0
    k = enc.keys(traj).reshape(8, 3)
    np.testing.assert_allclose(np.linalg.norm(k, axis=1), 1 / np.sqrt(8), atol=1e-6)


def test_fingerprints():
    a, b = FourierEncoder(), FourierEncoder()
    assert a.fingerprint == b.fingerprint and a.fingerprint.startswith("sha256:")
    assert FourierEncoder(n_bands=7).fingerprint != a.fingerprint
    assert FourierEncoder(normalization="per_token").fingerprint != a.fingerprint
    assert FourierEncoder(scale=1 / 32).fingerprint != a.fingerprint
    assert CoordinateEncoder().fingerprint != a.fingerprint
    w = {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}
    base = fingerprint_of({"c": 1}, w)
    assert fingerprint_of({"c": 1}, {"w": w["w"].copy()}) == base
    w2 = w["w"].copy()
    w2[1, 2] = np.nextafter(w2[1, 2], np.float32(100))  # one ulp of one weight
    assert fingerprint_of({"c": 1}, {"w": w2}) != base
    assert fingerprint_of({"c": 1}, {"w": w["w"].reshape(3, 2)}) != base


def test_bad_config():
    with pytest.raises(ConfigError, match="n_bands"):
        FourierEncoder(n_bands=0)
    with pytest.raises(ConfigError, match="normalization"):
        FourierEncoder(normalization="l1")
    with pytest.raises(ConfigError, match="channels"):
        CoordinateEncoder(channels=("x", "z"))
    with pytest.raises(ConfigError, match="scale"):
        CoordinateEncoder(scale=float("nan"))


def test_zero_norm_latents_are_refused():
    lat = np.ones((3, 2, 4))
    lat[1] = 0
    with pytest.raises(ZeroNormError, match="row 1"):
        normalize(lat, "flat", (2, 4))
    lat = np.ones((3, 2, 4))
    lat[2, 1] = 0
    with pytest.raises(ZeroNormError, match="row 2, token 1"):
        normalize(lat, "per_token", (2, 4))
