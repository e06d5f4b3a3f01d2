"""Pairwise registration: one interface (``PairwiseMethod``), methods made by name.

>>> from recon.pairwise import make_method
>>> method = make_method("sift-refit")
>>> result = method.register(frame_a, frame_b)  # result.T_a_b maps camera b's points into camera a

The geometric baselines register themselves on import. ``learned`` (the UnsupervisedR&R model,
``recon.pairwise.learned``) is registered lazily: torch is imported only when it is first made.
"""

from recon.pairwise import baselines as _baselines  # noqa: F401  (registers the baselines)
from recon.pairwise.base import (
    METHODS,
    PairwiseMethod,
    PairwiseMethodBase,
    correspondence_information,
    make_method,
    method_names,
    register_many,
    register_method,
)

register_method("learned", "recon.pairwise.learned:LearnedMethod")

__all__ = [
    "METHODS",
    "PairwiseMethod",
    "PairwiseMethodBase",
    "correspondence_information",
    "make_method",
    "method_names",
    "register_many",
    "register_method",
]
