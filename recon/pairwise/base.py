"""The pairwise-registration interface, the method registry, and helpers every method shares.

A pairwise method registers frame b to frame a and returns a ``PairResult`` whose ``T_a_b`` maps
points of camera b into camera a (see ``recon.types``). Methods are built by name::

    method = make_method("sift-refit", ratio=0.8)
    result = method.register(frame_a, frame_b)

``METHODS`` maps each name to a factory. A factory may also be registered as a ``"module:attribute"``
string: it is imported only when the method is first made, so that heavy dependencies (torch for
``learned``) are not loaded by code that only uses the geometric baselines.
"""

from __future__ import annotations

import importlib
import inspect
import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from recon.errors import ConfigError
from recon.geometry import skew, transform_points
from recon.types import Frame, PairResult

log = logging.getLogger(__name__)


@runtime_checkable
class PairwiseMethod(Protocol):
    """Registers frame b to frame a.

    ``register`` returns a ``PairResult`` with ``T_a_b`` (points of camera b into camera a) and its
    own wall-clock ``seconds``; on bad input it returns ``PairResult.failed(reason)`` and never raises
    or returns NaN. Methods may also define ``register_many(pairs)`` (e.g. to batch on a GPU);
    call it through ``recon.pairwise.register_many``, which falls back to a loop.
    """

    name: str

    def register(self, frame_a: Frame, frame_b: Frame) -> PairResult: ...


class PairwiseMethodBase(ABC):
    """Optional base class: times ``_register``, guards against non-finite poses, loops ``register_many``."""

    name: str = ""

    def register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        """``T_a_b`` and its uncertainty; ``seconds`` is measured here around ``_register``."""
        start = time.perf_counter()
        result = self._register(frame_a, frame_b)
        if result.success and not (np.all(np.isfinite(result.T_a_b)) and np.all(np.isfinite(result.information))):
            result = PairResult.failed("non-finite pose or information matrix")
        result.seconds = time.perf_counter() - start
        return result

    def register_many(self, pairs: list[tuple[Frame, Frame]]) -> list[PairResult]:
        """One ``register`` per (frame_a, frame_b) pair, in order."""
        return [self.register(a, b) for a, b in pairs]

    @abstractmethod
    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        """The method itself; ``seconds`` is filled in by ``register``."""


def register_many(method: PairwiseMethod, pairs: list[tuple[Frame, Frame]]) -> list[PairResult]:
    """Register each (frame_a, frame_b) pair with ``method``, batched where the method supports it."""
    many = getattr(method, "register_many", None)
    if callable(many):
        return list(many(pairs))
    return [method.register(a, b) for a, b in pairs]


class LazyFactory:
    """A factory named by ``"package.module:attribute"``, imported on first call."""

    def __init__(self, target: str) -> None:
        if ":" not in target:
            raise ValueError(f"lazy factory {target!r} must look like 'package.module:attribute'")
        self.target = target

    def resolve(self) -> Callable[..., PairwiseMethod]:
        module_name, attribute = self.target.split(":", 1)
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise ConfigError(f"{self.target} cannot be imported: {exc}") from exc
        try:
            return getattr(module, attribute)
        except AttributeError:
            raise ConfigError(f"{module_name} defines no {attribute!r} (registered as {self.target!r})") from None

    def __call__(self, **options: Any) -> PairwiseMethod:
        return self.resolve()(**options)

    def __repr__(self) -> str:
        return f"LazyFactory({self.target!r})"


METHODS: dict[str, Callable[..., PairwiseMethod]] = {}
"""Method name -> factory taking the method's options as keyword arguments."""


def register_method(name: str, factory: Callable[..., PairwiseMethod] | str) -> None:
    """Add (or replace) the factory for ``name``; a ``"module:attribute"`` string is imported lazily."""
    METHODS[name] = LazyFactory(factory) if isinstance(factory, str) else factory


def method_names() -> list[str]:
    """Registered method names, sorted."""
    return sorted(METHODS)


def make_method(name: str, **options: Any) -> PairwiseMethod:
    """Build the method registered as ``name`` with keyword ``options``.

    Raises ConfigError for an unknown name (listing the known ones), an option the factory does not
    take, or a lazily registered module that cannot be imported.
    """
    if name not in METHODS:
        raise ConfigError(f"unknown pairwise method {name!r} (known: {', '.join(method_names())})")
    factory = METHODS[name]
    if isinstance(factory, LazyFactory):
        factory = factory.resolve()
        # The module may have registered a factory of its own when imported; prefer it.
        if not isinstance(METHODS.get(name), LazyFactory):
            factory = METHODS[name]
    _check_options(name, factory, options)
    try:
        return factory(**options)
    except TypeError as exc:  # an option a **options factory passes on and its target does not take
        raise ConfigError(f"pairwise method {name!r}: {exc}") from exc


def _check_options(name: str, factory: Callable[..., Any], options: dict[str, Any]) -> None:
    """ConfigError naming the accepted options when ``options`` holds one ``factory`` does not take."""
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):  # builtins without a signature: let the call decide
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    accepted = [k for k, p in params.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(
            f"pairwise method {name!r} has no option(s) {', '.join(unknown)} (options: {', '.join(accepted) or 'none'})"
        )


def correspondence_information(
    points_a: np.ndarray,
    points_b: np.ndarray,
    T_a_b: np.ndarray,
    weights: np.ndarray | None = None,
    min_sigma: float = 0.002,
) -> tuple[np.ndarray, float]:
    """Information matrix of ``T_a_b`` from (weighted) point-to-point correspondences, and the residual sigma.

    points_a, points_b: (N, 3) corresponding points in cameras a and b, metres; weights: (N,) >= 0 or None
    (all 1). With a left perturbation ``exp(xi) T_a_b``, xi = (rotation, translation), the residual
    ``p_a - T_a_b p_b`` of each correspondence has Jacobian ``[-[q]x, I]`` with ``q = T_a_b p_b`` (camera a).
    Returns ``sum_k w_k J_k^T J_k / sigma^2`` (6, 6), ordered (rotation, translation), where sigma (metres) is
    the weighted per-axis RMS residual, floored at ``min_sigma`` so that a handful of exact fits does not claim
    certainty. No correspondences (or all weights 0): zeros and an infinite sigma.
    """
    q = transform_points(T_a_b, np.asarray(points_b, dtype=np.float64))
    residual = np.asarray(points_a, dtype=np.float64) - q
    w = np.ones(len(q)) if weights is None else np.asarray(weights, dtype=np.float64)
    w_sum = float(w.sum())
    if len(q) == 0 or w_sum <= 0:
        return np.zeros((6, 6)), float("inf")
    sigma = max(float(np.sqrt(np.sum(w * np.sum(residual**2, axis=1)) / (3.0 * w_sum))), min_sigma)
    # Sum of w_k J_k^T J_k with J_k = [-[q_k]x, I]: closed form in the weighted sums of q and q q^T.
    info = np.zeros((6, 6))
    sum_q = w @ q
    qq = (q * w[:, None]).T @ q  # sum of w [q]x^T [q]x = sum w (|q|^2 I - q q^T)
    info[:3, :3] = np.trace(qq) * np.eye(3) - qq
    info[:3, 3:] = skew(sum_q)  # sum of w (-[q]x)^T I = w [q]x
    info[3:, :3] = skew(sum_q).T
    info[3:, 3:] = w_sum * np.eye(3)
    return info / sigma**2, sigma
