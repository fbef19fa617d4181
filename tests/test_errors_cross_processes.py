"""Errors raised in worker processes reach the parent as themselves: each pickles and unpickles (an exception pickles
its args only, so one whose __init__ takes others needs __reduce__), and a collection worker replaces one that does not
by a StampError naming it, since an error that fails to unpickle breaks the pool again (BrokenProcessPool)."""

import pickle

import datagen.collection  # noqa: F401  (its errors: every StampError subclass is imported below)
import train.eval  # noqa: F401
from datagen.collection import _survives_pickling
from stamp_ms.errors import StampError
from train.rollout.runner import EvalResult, EvaluationAborted


def subclasses(cls: type) -> list[type]:
    return [c for s in cls.__subclasses__() for c in (s, *subclasses(s))]


def test_every_stamp_error_round_trips():
    partial = EvalResult(episodes=[], plan_ms=[1.0], plan_batch=[1], observe_ms=[], num_envs=1, wall_s=2.0)
    made = {EvaluationAborted: EvaluationAborted("stopped", partial)}
    classes = subclasses(StampError)
    assert EvaluationAborted in classes and len(classes) > 3
    for cls in classes:
        e = made.get(cls) or cls("what went wrong")
        back = pickle.loads(pickle.dumps(e))
        assert type(back) is cls and str(back) == str(e), cls
    assert pickle.loads(pickle.dumps(made[EvaluationAborted])).partial == partial


class TwoArguments(Exception):
    """Pickles (its args: one string) but does not unpickle: __init__ wants two."""

    def __init__(self, a: str, b: str) -> None:
        super().__init__(f"{a} {b}")


def test_an_error_that_does_not_unpickle_is_told_apart():
    pickle.dumps(TwoArguments("x", "y"))
    assert _survives_pickling(ValueError("fine")) and not _survives_pickling(TwoArguments("x", "y"))
