"""Which weights and methods the stages use (``recon.stages.checkpoints``)."""

from __future__ import annotations

from recon.config import load_config
from recon.stages.checkpoints import make_fallback_method


def test_the_fallback_method_is_built_unless_off_or_the_same_as_the_first() -> None:
    fallback = make_fallback_method(load_config())  # learned first, sift-refit as the fallback
    assert fallback is not None and fallback.name == "sift-refit"
    assert make_fallback_method(load_config(overrides=["register.fallback_method=none"])) is None
    assert make_fallback_method(load_config(overrides=["register.method=sift-refit"])) is None
    learned = make_fallback_method(load_config(overrides=["register.method=sift", "register.fallback_method=learned"]))
    assert learned is not None and learned.name == "learned"
