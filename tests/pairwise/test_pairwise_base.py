"""The pairwise interface and registry: names, options, lazy factories, information matrices."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from recon.errors import ConfigError
from recon.geometry import make_pose, so3_exp, transform_points
from recon.pairwise import METHODS, correspondence_information, make_method, method_names, register_many
from recon.pairwise.base import LazyFactory, PairwiseMethod, register_method
from recon.pairwise.baselines import Identity, KeypointRansac, kabsch
from recon.types import Frame, Intrinsics, PairResult


def _frame(index: int) -> Frame:
    intrinsics = Intrinsics(50.0, 50.0, 16.0, 12.0, 32, 24)
    return Frame(index, float(index), np.zeros((24, 32, 3), np.uint8), np.ones((24, 32), np.float32), intrinsics)


def test_baselines_are_registered() -> None:
    names = method_names()
    for name in ("identity", "sift", "sift-refit", "orb", "fpfh", "odometry-p2p", "odometry-hybrid", "learned"):
        assert name in names


def test_unknown_method_is_a_config_error_listing_the_names() -> None:
    with pytest.raises(ConfigError) as info:
        make_method("no-such-method")
    assert "no-such-method" in str(info.value)
    assert "sift-refit" in str(info.value) and "odometry-hybrid" in str(info.value)


def test_unknown_option_is_a_config_error_listing_the_options() -> None:
    with pytest.raises(ConfigError) as info:
        make_method("sift", no_such_option=1)
    assert "no_such_option" in str(info.value) and "ratio" in str(info.value)


def test_make_method_passes_options_and_names() -> None:
    method = make_method("sift-refit", ratio=0.7)
    assert isinstance(method, KeypointRansac) and isinstance(method, PairwiseMethod)
    assert method.name == "sift-refit" and method.ratio == 0.7 and method.refit_iterations > 0
    assert make_method("sift").refit_iterations == 0


def test_lazy_factory_is_imported_on_first_use(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(METHODS, "lazy-identity", METHODS["identity"])
    register_method("lazy-identity", "recon.pairwise.baselines:Identity")
    assert isinstance(METHODS["lazy-identity"], LazyFactory)
    assert isinstance(make_method("lazy-identity"), Identity)


def test_lazy_factory_with_a_missing_attribute_is_a_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(METHODS, "broken", LazyFactory("recon.pairwise.baselines:NoSuchThing"))
    with pytest.raises(ConfigError, match="NoSuchThing"):
        make_method("broken")


def test_importing_the_baselines_does_not_import_torch() -> None:
    code = "import sys, recon.pairwise; recon.pairwise.make_method('sift'); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "False"


def test_identity_method_and_register_many() -> None:
    method = make_method("identity")
    results = register_many(method, [(_frame(0), _frame(1)), (_frame(1), _frame(2))])
    assert len(results) == 2
    for result in results:
        assert result.success and result.confidence == 0.0
        np.testing.assert_array_equal(result.T_a_b, np.eye(4))
        assert result.seconds >= 0.0


def test_register_many_falls_back_to_a_loop() -> None:
    class OnlyRegister:
        name = "only-register"

        def register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
            return PairResult(T_a_b=np.eye(4), success=True, reason=f"{frame_a.index}-{frame_b.index}")

    results = register_many(OnlyRegister(), [(_frame(0), _frame(3)), (_frame(5), _frame(7))])
    assert [r.reason for r in results] == ["0-3", "5-7"]


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    return make_pose(so3_exp(rng.normal(scale=0.3, size=3)), rng.normal(scale=0.5, size=3))


def test_kabsch_recovers_a_rigid_motion() -> None:
    rng = np.random.default_rng(0)
    T = _random_pose(rng)
    points_b = rng.normal(size=(30, 3))
    np.testing.assert_allclose(kabsch(transform_points(T, points_b), points_b), T, atol=1e-9)


def test_correspondence_information_is_jtj_of_a_left_perturbation() -> None:
    rng = np.random.default_rng(1)
    T = _random_pose(rng)
    points_b = rng.normal(size=(40, 3)) + [0, 0, 2]
    noise = rng.normal(scale=0.01, size=(40, 3))
    points_a = transform_points(T, points_b) + noise
    info, sigma = correspondence_information(points_a, points_b, T)
    # Numerical Jacobian of the transformed points under exp(xi) T, xi = (rotation, translation).
    eps = 1e-6
    J = np.zeros((40 * 3, 6))
    base = transform_points(T, points_b).reshape(-1)
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        perturbed = make_pose(so3_exp(xi[:3]), xi[3:]) @ T
        J[:, k] = (transform_points(perturbed, points_b).reshape(-1) - base) / eps
    expected_sigma = np.sqrt(np.mean(np.sum(noise**2, axis=1)) / 3)
    assert sigma == pytest.approx(expected_sigma)
    np.testing.assert_allclose(info, J.T @ J / sigma**2, rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(info, info.T)
    assert np.all(np.linalg.eigvalsh(info) > 0)


def test_weighted_information_counts_each_correspondence_by_its_weight() -> None:
    rng = np.random.default_rng(2)
    T = _random_pose(rng)
    points_b = rng.normal(size=(30, 3)) + [0, 0, 2]
    points_a = transform_points(T, points_b) + rng.normal(scale=0.01, size=(30, 3))
    weights = rng.integers(0, 3, size=30).astype(float)
    # Weight w is the same as the correspondence repeated w times.
    repeated = np.repeat(np.arange(30), weights.astype(int))
    weighted, sigma_w = correspondence_information(points_a, points_b, T, weights=weights)
    plain, sigma_p = correspondence_information(points_a[repeated], points_b[repeated], T)
    np.testing.assert_allclose(weighted, plain, rtol=1e-9)
    assert sigma_w == pytest.approx(sigma_p)
    zero, sigma0 = correspondence_information(points_a, points_b, T, weights=np.zeros(30))
    assert not zero.any() and sigma0 == float("inf")
