"""Which weights and methods the stages use (``recon.stages.checkpoints``)."""

from __future__ import annotations

from recon.config import load_config
from recon.model.augment import roll_frame
from recon.pairwise import make_method
from recon.pairwise.learned import LearnedRegistration
from recon.stages.checkpoints import make_fallback_method, roll_searching, train_skip_reason
from recon.synthetic import SyntheticConfig, render_sequence


def test_the_fallback_method_is_built_unless_off_or_the_same_as_the_first() -> None:
    fallback = make_fallback_method(load_config())  # learned first, sift-refit as the fallback
    assert fallback is not None and fallback.name == "sift-refit"
    assert make_fallback_method(load_config(overrides=["register.fallback_method=none"])) is None
    assert make_fallback_method(load_config(overrides=["register.method=sift-refit"])) is None
    learned = make_fallback_method(load_config(overrides=["register.method=sift", "register.fallback_method=learned"]))
    assert learned is not None and learned.name == "learned"


def test_only_the_learned_method_trains() -> None:
    """The adapted weights serve ``register.method=learned`` alone, so no other method pays for training them."""
    assert train_skip_reason(load_config(), 100) is None
    assert "does not use the trained model" in train_skip_reason(
        load_config(overrides=["register.method=sift-refit"]), 100
    )
    assert "too short" in train_skip_reason(load_config(), 20)


def test_the_roll_search_is_switched_off_inside_and_back_on_after() -> None:
    seq = render_sequence(SyntheticConfig(n_frames=8, width=128, height=96)).to_sequence()
    a, b = seq[0], roll_frame(seq[6], 60.0)
    method = LearnedRegistration()
    encoded: list[int] = []
    method.encoder.register_forward_hook(lambda _m, inputs, _o: encoded.append(len(inputs[0])))
    with roll_searching(method, False):
        first = method.register(a, b)
    assert sum(encoded) == 2 and method.roll_search  # both frames, no search; restored
    assert first.confidence < method.config.roll_search_below  # so that outside, the search runs
    method.register(a, roll_frame(seq[6], 60.0))
    assert sum(encoded) == 2 + 1 + len(method.config.roll_search_test)
    sift = make_method("sift")
    with roll_searching(sift, True):
        assert not hasattr(sift, "roll_search")
