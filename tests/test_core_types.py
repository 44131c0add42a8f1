import numpy as np
import pytest

from vla_bench.metrics import Rate, chain_metrics, wilson
from vla_bench.types import ActionError, ActionSpec, EpisodeResult, EpisodeSpec, EvalProtocol, SubtaskResult

SPEC = ActionSpec(dim=7, low=(-1,) * 7, high=(1,) * 7, gripper_index=6)


def test_validate_accepts_action_and_chunk():
    assert SPEC.validate(np.zeros(7)).shape == (1, 7)
    assert SPEC.validate(np.zeros((4, 7))).shape == (4, 7)
    assert SPEC.validate([0.0] * 7).dtype == np.float64


@pytest.mark.parametrize("bad, words", [
    (np.zeros(6), "shape (6,)"), (np.zeros((2, 8)), "(k, 7)"), (np.zeros((0, 7)), "k >= 1"),
    (np.array([0, 0, np.nan, 0, 0, 0, 1.0]), "NaN in action 0"),
    (np.array([[0] * 7, [0, 0, 0, 0, np.inf, 0, 1]]), "inf in action 1 of the chunk, dimension 4"),
    ("left", "not numeric"),
])
def test_validate_names_the_problem(bad, words):
    with pytest.raises(ActionError, match=None) as info:
        SPEC.validate(bad)
    assert words in str(info.value)


def test_episode_spec_round_trip():
    spec = EpisodeSpec("calvin", "ABC_D", "seq0001", 1, "open_drawer", ("open_drawer", "lift"), 7,
                       ("a", "b"), {"scene_obs": [0.0] * 24}, 360)
    again = EpisodeSpec.from_dict(spec.to_dict())
    assert again == spec and again.init_state == spec.init_state


def test_protocol_fingerprint_tracks_constants():
    a = EvalProtocol("x", "s", "1", {"max_steps": 10})
    assert a.fingerprint() == EvalProtocol("x", "s", "1", {"max_steps": 10}).fingerprint()
    assert a.fingerprint() != EvalProtocol("x", "s", "1", {"max_steps": 11}).fingerprint()
    assert a.fingerprint() != EvalProtocol("x", "s", "1", {"max_steps": 10}, deviations=("egl",)).fingerprint()
    # the typed fields the runner acts on are part of what a number means
    assert a.fingerprint() != EvalProtocol("x", "s", "1", {"max_steps": 10}, control_hz=20).fingerprint()
    assert a.fingerprint() != EvalProtocol("x", "s", "1", {"max_steps": 10},
                                           reset_policy_each_subtask=True).fingerprint()
    with pytest.raises(ValueError, match="control_hz"):
        EvalProtocol("x", "s", "1", control_hz=0)


def test_complex_and_string_actions_are_rejected():
    spec = ActionSpec(dim=2, low=(-1, -1), high=(1, 1))
    for bad in (np.array([1 + 2j, 0]), np.array(["1", "2"]), [object(), 1]):
        with pytest.raises(ActionError, match="not numeric"):
            spec.validate(bad)
    assert spec.validate(np.array([1, 0], dtype=np.int32)).dtype == np.float64


def test_wilson_matches_textbook_values():
    lo, hi = wilson(5, 10)
    assert abs(lo - 0.2366) < 1e-4 and abs(hi - 0.7634) < 1e-4
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-4
    assert wilson(0, 0) == (0.0, 1.0)
    for n in (3, 7, 24, 100):  # exact ends: a rate of 0 % or 100 % has an interval touching it
        assert wilson(0, n)[0] == 0.0 and wilson(n, n)[1] == 1.0
    assert Rate(3, 4).value == 0.75


def _chain(eid, names, k):
    subs = [SubtaskResult(n, i < k, 10) for i, n in enumerate(names[: k + 1])]
    return EpisodeResult(eid, int(eid[1:]), names[0], k == len(names), subtasks_completed=k, subtasks=subs)


def test_chain_metrics():
    names = ["a", "b", "c", "d", "e"]
    rs = [_chain("e0", names, 5), _chain("e1", names, 2), _chain("e2", ["b", "a", "c", "d", "e"], 0)]
    m = chain_metrics(rs)
    assert [r.k for r in m.in_a_row] == [2, 2, 1, 1, 1]
    assert abs(m.avg_len - 7 / 3) < 1e-12
    assert (m.per_subtask["a"].k, m.per_subtask["a"].n) == (2, 2)
    assert (m.per_subtask["b"].k, m.per_subtask["b"].n) == (2, 3)   # failed as the first of e2
    assert (m.per_subtask["c"].k, m.per_subtask["c"].n) == (1, 2)   # failed in e1
    assert "f" not in m.per_subtask
