"""commands.verify.compare.fold, fold_guarded and BackendStats: the step-by-step comparison behind
verify's verdict, on hand-made gates (a GateForward with chosen logits and rounding bounds) so
that each rule is met exactly at its edge (issue 26: these functions were reached by no test the
mutation run selected):

* a flip is within bound only when both choices are admissible (gap <= scale x the two bounds);
  otherwise unexplained, and so is one of a sub-policy outside 0..d_G-1;
* where k agrees, an action element may differ by tol (<= tol passes, more fails), plus the
  sub-policy stage's bound when one is given; a non-finite action fails and is never counted in
  the largest difference; k must be the first maximum of the backend's own logits;
* the first failure is the first bad step of the first batch that has one, with its reason, its
  place, the margin, the bound (x scale) and the first differing action element (NaN first);
* a refused row must come back as the code with the safe action bit for bit (-0.0 is not 0.0);
* BackendStats passes only with every failure count at zero, and its report says what it counted.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from hcexport.analysis.exact import ARBITRATION_KEYS
from hcexport.commands.verify.compare import BackendStats, BitIdentity, _first_diff, fold, fold_guarded
from hcexport.reference import GateForward

from factories import random_checkpoint

E = 1e-6
LOGITS = np.array([[1.0, 0.0, -1.0],      # 0, clearly
                   [0.5, 0.5 - E, 0.0],   # 0, and 1 within rounding (gap E <= 2E)
                   [0.0, 2.0, 1.0],       # 1, clearly
                   [0.5, 0.5 - 3 * E, 0.0]])  # 0; 1 is 3E below: outside 2E, inside 4E (scale 2)
OBS = np.arange(8, dtype=np.float32).reshape(4, 2)


@pytest.fixture
def gf():
    return GateForward(logits=LOGITS.copy(), error_bound=np.full(LOGITS.shape, E))


def ref():
    k = np.array([0, 0, 1, 0])
    a = np.array([[0.1, -0.2], [0.3, 0.4], [-0.5, 0.6], [0.7, -0.8]])
    return k, a


def test_identical_steps_pass_and_are_counted(gf):
    k, a = ref()
    s = BackendStats()
    fold(s, gf, OBS, k, a, k.copy(), a.copy(), tol=1e-6)
    assert (s.steps, s.agree, s.flips_within_bound, s.flips_unexplained, s.action_mismatches) == (4, 4, 0, 0, 0)
    assert s.passed() and s.first_failure is None and s.max_abs_action_diff == 0.0
    assert s.max_flip_bound == pytest.approx(2 * E)


def test_a_flip_is_within_bound_only_where_both_choices_are_admissible(gf):
    k, a = ref()
    near = k.copy()
    near[1] = 1  # within 2E
    s = BackendStats()
    fold(s, gf, OBS, k, a, near, a, tol=1e-6)
    assert (s.agree, s.flips_within_bound, s.flips_unexplained, s.passed()) == (3, 1, 0, True)
    far = k.copy()
    far[3] = 1  # 3E below: outside the certified bound
    s = BackendStats()
    fold(s, gf, OBS, k, a, far, a, tol=1e-6, where={"episode": 2})
    assert (s.flips_within_bound, s.flips_unexplained, s.passed()) == (0, 1, False)
    f = s.first_failure
    assert (f["episode"], f["step"], f["reason"], f["reference_subpolicy"], f["backend_subpolicy"]) == \
        (2, 3, "unexplained sub-policy flip", 0, 1)
    assert f["observation"] == [6.0, 7.0] and f["margin"] == pytest.approx(3 * E) and f["bound"] == pytest.approx(2 * E)
    wide = BackendStats()
    fold(wide, gf, OBS, k, a, far, a, tol=1e-6, bound_scale=2.0)  # 3E <= 2 x 2E
    assert (wide.flips_within_bound, wide.flips_unexplained) == (1, 0)
    s = BackendStats()
    fold(s, gf, OBS, k, a, far, a, tol=1e-6, bound_scale=2.0, where={})
    assert s.first_failure is None
    s = BackendStats()
    bad = k.copy()
    bad[1] = 3  # no such sub-policy
    fold(s, gf, OBS, k, a, bad, a, tol=1e-6, bound_scale=1e9)
    assert s.flips_unexplained == 1 and s.first_failure["step"] == 1


def test_an_action_may_differ_by_tol_and_the_stage_bound_not_more(gf):
    k, a = ref()
    tol = 2.0 ** -10
    at = a.copy()
    at[2, 1] += tol  # exactly tol
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, at, tol=tol)
    assert s.passed() and s.max_abs_action_diff == pytest.approx(tol)
    over = a.copy()
    over[2, 1] += 2 * tol
    over[3, 0] += 4 * tol
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, over, tol=tol)
    assert (s.action_mismatches, s.passed()) == (2, False) and s.max_abs_action_diff == pytest.approx(4 * tol)
    f = s.first_failure
    assert f["step"] == 2 and f["reason"] == f"|delta action| {2 * tol:.3g} > {tol:g}"
    assert f["first_differing_action"] == {"index": 1, "reference": a[2, 1], "backend": over[2, 1]}
    bound = np.zeros_like(a)
    bound[2, 1] = 1.5 * tol
    bound[3, 0] = 3.5 * tol
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, over, tol=tol, action_bound=bound)
    assert s.passed()
    bound[3, 0] = 2.5 * tol
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, over, tol=tol, action_bound=bound)
    assert s.action_mismatches == 1 and s.first_failure["reason"].endswith(" + the sub-policy stage's rounding bound")
    # on a flipped step the actions are not compared
    s = BackendStats()
    flipped = k.copy()
    flipped[1] = 1
    wild = a.copy()
    wild[1] += 10.0
    fold(s, gf, OBS, k, a, flipped, wild, tol=tol)
    assert s.passed() and s.max_abs_action_diff == 0.0


def test_a_non_finite_action_fails_and_is_not_a_difference(gf):
    k, a = ref()
    nan = a.copy()
    nan[1, 0] = np.nan
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, nan, tol=1e-6)
    assert (s.nonfinite_actions, s.action_mismatches, s.passed(), s.max_abs_action_diff) == (1, 0, False, 0.0)
    assert s.first_failure["reason"] == "non-finite action" and s.first_failure["first_differing_action"]["index"] == 0
    inf = a.copy()
    inf[0, 1] = -np.inf
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, inf, tol=1e-6)
    assert s.nonfinite_actions == 1 and s.first_failure["step"] == 0


def test_k_must_be_the_first_maximum_of_the_backends_own_logits(gf):
    k, a = ref()
    own = LOGITS.astype(np.float32).copy()
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, a, tol=1e-6, own_logits=own)
    assert s.passed() and s.argmax_mismatches == 0
    assert s.max_abs_logit_diff == pytest.approx(float(np.abs(own.astype(np.float64) - LOGITS).max()))
    tie = own.copy()
    tie[2] = [1.0, 1.0, 0.0]  # its own logits tie, and k = 1 is not their first maximum
    tie_k = k.copy()
    tie_k[2] = 1
    s = BackendStats()
    fold(s, gf, OBS, k, a, tie_k, a, tol=1e-6, own_logits=tie)
    assert s.argmax_mismatches == 1 and not s.passed()
    assert s.first_failure["reason"] == "k is not the first maximum of its own logits (tie rule)"
    assert s.first_failure["step"] == 2
    # the logit difference is taken over finite rows with k >= 0 only
    huge = own.copy()
    huge[1] = [1e30, 0, 0]
    nan = a.copy()
    nan[1, 0] = np.nan
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, nan, tol=1e-6, own_logits=huge)
    assert s.max_abs_logit_diff < 1.0


def test_the_first_failure_is_kept_across_batches(gf):
    k, a = ref()
    far = k.copy()
    far[3] = 1
    s = BackendStats()
    fold(s, gf, OBS, k, a, k, a, tol=1e-6, where={"episode": 0})
    fold(s, gf, OBS, k, a, far, a, tol=1e-6, where={"episode": 1})
    nan = a.copy()
    nan[0, 0] = np.nan
    fold(s, gf, OBS, k, a, k, nan, tol=1e-6, where={"episode": 2})
    assert s.first_failure["episode"] == 1 and s.steps == 12 and s.agree == 11


def test_flips_are_arbitrated_when_the_policy_is_given(tmp_path):
    from hcexport.formats import checkpoint
    from hcexport.reference import gate_forward

    policy = checkpoint.to_policy(checkpoint.load(random_checkpoint(tmp_path / "m.pt", obs_dim=5, act_dim=1,
                                                                    num_subpolicies=4, gate_hidden=(8,), seed=1)))
    x = np.random.default_rng(0).standard_normal((6, 5)).astype(np.float32)
    g = gate_forward(policy, x)
    k = g.reference_k
    other = (k + 1) % 4
    a = np.zeros((6, 1))
    s = BackendStats()
    fold(s, g, x, k, a, other, a, tol=1e-6, policy=policy)
    assert sum(s.flips_arbitrated.values()) == 6 == s.flips_unexplained + s.flips_within_bound
    assert s.flips_arbitrated["torch_right"] == 6 and set(s.flips_arbitrated) == set(ARBITRATION_KEYS)
    plain = BackendStats()
    fold(plain, g, x, k, a, other, a, tol=1e-6)
    assert sum(plain.flips_arbitrated.values()) == 0


def test_a_refused_row_must_be_the_code_with_the_safe_action_bit_for_bit():
    refused = np.array([False, True, True, False])
    safe = np.array([0.0, -0.5], np.float32)
    k = np.array([2, -2, -2, 1])
    acts = np.array([[0.1, 0.1], [0.0, -0.5], [0.0, -0.5], [0.3, 0.3]], np.float32)
    s = BackendStats()
    fold_guarded(s, refused, OBS, k, acts, safe, -2, where={"episode": 4})
    assert (s.steps, s.guard_refusals, s.guard_mismatches, s.passed()) == (2, 2, 0, True)
    neg = acts.copy()
    neg[2, 0] = -0.0
    s = BackendStats()
    fold_guarded(s, refused, OBS, k, neg, safe, -2, where={"episode": 4})
    assert (s.guard_mismatches, s.passed()) == (1, False)
    f = s.first_failure
    assert (f["episode"], f["step"], f["reference_subpolicy"], f["backend_subpolicy"]) == (4, 2, -2, -2)
    assert f["reason"] == "outside the training ranges, but not refused with code -2 and the safe action"
    assert f["observation"] == [4.0, 5.0] and np.isnan(f["margin"]) and np.isnan(f["bound"])
    wrong = k.copy()
    wrong[1] = 0
    s = BackendStats()
    fold_guarded(s, refused, OBS, wrong, acts, safe, -2)
    assert s.guard_mismatches == 1 and s.first_failure["step"] == 1 and s.first_failure["backend_subpolicy"] == 0


@pytest.mark.parametrize("field", ["flips_unexplained", "action_mismatches", "nonfinite_actions", "argmax_mismatches",
                                   "guard_mismatches"])
def test_any_failure_count_fails_the_backend(field):
    s = BackendStats()
    assert s.passed()
    setattr(s, field, 1)
    assert not s.passed()


def test_the_report_says_what_was_counted():
    s = BackendStats()
    assert s.to_json()["subpolicy_agreement"] == 1.0 and s.to_json()["return_mean"] is None
    assert s.to_json()["return_std"] is None
    s.steps, s.agree, s.returns, s.arbitration_seconds = 8, 6, [1.0, 3.0], 0.123456
    s.flips_within_bound, s.max_abs_action_diff = 2, 0.5
    j = s.to_json()
    assert (j["subpolicy_agreement"], j["return_mean"], j["return_std"], j["arbitration_seconds"]) == (0.75, 2.0, 1.0, 0.1235)
    assert (j["steps"], j["flips_within_bound"], j["max_abs_action_diff"], j["returns"]) == (8, 2, 0.5, [1.0, 3.0])
    assert set(j) - set(s.to_json(open_loop_only=True)) == {"returns", "return_mean", "return_std", "first_divergence"}
    for key in ("flips_unexplained", "nonfinite_actions", "action_mismatches", "guard_refusals", "guard_mismatches",
                "argmax_mismatches", "max_abs_logit_diff", "max_flip_bound", "flips_arbitrated", "first_failure"):
        assert j[key] == (dict(s.flips_arbitrated) if key == "flips_arbitrated" else getattr(s, key)), key


def test_the_first_differing_action_is_the_largest_nan_first():
    assert _first_diff(np.array([0.0, 1.0, 2.0]), np.array([0.1, 1.5, 2.2])) == {"index": 1, "reference": 1.0,
                                                                                  "backend": 1.5}
    d = _first_diff(np.array([0.0, 1.0, 2.0]), np.array([5.0, np.nan, 2.0]))
    assert d["index"] == 1 and np.isnan(d["backend"])


# -- what the second run found: counts that must add up, inputs of other dtypes, no warnings ---------

def test_every_count_adds_up_over_batches(gf):
    k, a = ref()
    near, far = k.copy(), k.copy()
    near[1], far[3] = 1, 1
    nan = a.copy()
    nan[0, 0] = np.nan
    over = a.copy()
    over[2, 1] += 1.0
    own = LOGITS.astype(np.float32).copy()
    own[2] = [1.0, 1.0, 0.0]
    s = BackendStats()
    for _ in range(2):
        fold(s, gf, OBS, k, a, near, a, tol=1e-6)
        fold(s, gf, OBS, k, a, far, a, tol=1e-6)
        fold(s, gf, OBS, k, a, k, nan, tol=1e-6)
        fold(s, gf, OBS, k, a, k, over, tol=1e-6, own_logits=own)
    assert (s.flips_within_bound, s.flips_unexplained, s.nonfinite_actions, s.action_mismatches,
            s.argmax_mismatches, s.steps) == (2, 2, 2, 2, 2, 32)
    g = BackendStats()
    refused = np.array([False, True, True, False])
    safe = np.array([0.0, -0.5], np.float32)
    acts = np.array([[0.1, 0.1], [0.0, -0.5], [0.0, 0.5], [0.3, 0.3]], np.float32)
    for _ in range(2):
        fold_guarded(g, refused, OBS, np.array([2, -2, -2, 1]), acts, safe, -2)
    assert (g.steps, g.guard_refusals, g.guard_mismatches) == (4, 4, 2)


def test_arbitration_time_adds_up(tmp_path):
    from hcexport.formats import checkpoint
    from hcexport.reference import gate_forward

    policy = checkpoint.to_policy(checkpoint.load(random_checkpoint(tmp_path / "m.pt", obs_dim=5, act_dim=1,
                                                                    num_subpolicies=4, gate_hidden=(8,), seed=1)))
    x = np.random.default_rng(0).standard_normal((6, 5)).astype(np.float32)
    g = gate_forward(policy, x)
    k = g.reference_k
    s = BackendStats()
    fold(s, g, x, k, np.zeros((6, 1)), (k + 1) % 4, np.zeros((6, 1)), tol=1e-6, policy=policy)
    first = s.arbitration_seconds
    fold(s, g, x, k, np.zeros((6, 1)), (k + 1) % 4, np.zeros((6, 1)), tol=1e-6, policy=policy)
    assert 0 < first < s.arbitration_seconds < 60


def test_a_flip_of_torch_against_the_float64_choice_is_judged_at_the_same_scale(gf):
    k, a = ref()
    torch_k = k.copy()
    torch_k[3] = 1  # torch itself took 1, 3E below the float64 maximum
    backend_k = k.copy()  # the backend took the float64 maximum
    s = BackendStats()
    fold(s, gf, OBS, torch_k, a, backend_k, a, tol=1e-6, bound_scale=2.0)
    assert (s.flips_within_bound, s.flips_unexplained) == (1, 0)  # both admissible at scale 2


def test_other_dtypes_give_the_same_verdicts_and_no_warning(gf):
    import warnings

    k, a = ref()
    a = a.astype(np.float32).astype(np.float64)  # float32 values, so both dtypes hold them exactly
    nan = a.copy()
    nan[1, 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s32, s64 = BackendStats(), BackendStats()
        fold(s64, gf, OBS, k, a, k, nan, tol=1e-6)
        fold(s32, gf, OBS, k.astype(np.int32), a.astype(np.float32), k.astype(np.int32), nan.astype(np.float32), tol=1e-6)
        assert json.dumps(s32.to_json()) == json.dumps(s64.to_json())  # NaN is not equal to itself
        assert _first_diff(np.array([0.0, 1.0]), np.array([np.nan, 1.0]))["index"] == 0
    refused = np.array([0, 1, 1, 0])  # as integers
    safe = np.array([0.0, -0.5])  # float64
    acts = np.array([[0.1, 0.1], [0.0, -0.5], [0.0, -0.5], [0.3, 0.3]])  # float64
    g = BackendStats()
    fold_guarded(g, refused, OBS, np.array([2, -2, -2, 1], np.int32), acts, safe, -2)
    assert (g.guard_refusals, g.guard_mismatches, g.first_failure) == (2, 0, None)
    b64, b32 = BitIdentity(), BitIdentity()
    logits = LOGITS.astype(np.float32)
    off = a.copy()
    off[2, 1] = np.float32(off[2, 1]) + np.float32(2.0 ** -20)
    b64.fold("probes", {}, OBS, k, a.astype(np.float32).astype(np.float64), k, off.astype(np.float32).astype(np.float64),
             logits.astype(np.float64), logits.astype(np.float64))
    b32.fold("probes", {}, OBS, k, a.astype(np.float32), k, off.astype(np.float32), logits, logits)
    assert b64.to_json() == b32.to_json() and b32.identical == 3


def test_counts_of_one_phase_add_up_over_folds():
    rng = np.random.default_rng(1)
    obs, k = rng.standard_normal((4, 2)).astype(np.float32), np.array([0, 1, 2, 3])
    a = rng.uniform(-1, 1, (4, 2)).astype(np.float32)
    b = BitIdentity()
    b.fold("forced", {}, obs, k, a, k, a)
    b.fold("forced", {}, obs, k, a, (k + 1) % 4, a)
    assert b.to_json()["by_phase"] == {"forced": {"identical": 4, "steps": 8}}


def test_differences_are_taken_in_float64_and_inf_minus_inf_warns_nothing(gf):
    import warnings

    k = np.array([0, 0, 1, 0])
    ref_a = np.array([[1e-8], [0.0], [0.0], [0.0]], np.float32)
    got = np.array([[1.0], [0.0], [0.0], [0.0]], np.float32)
    s = BackendStats()
    fold(s, gf, OBS, k, ref_a, k, got, tol=0.999999995)  # 1 - 1e-8 in float64; float32 rounds it to 1
    assert s.passed() and s.max_abs_action_diff == 1.0 - float(np.float32(1e-8))
    inf = np.array([[np.inf], [0.0], [0.0], [0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = BackendStats()
        fold(t, gf, OBS, k, inf, k, inf, tol=1e-6)
        assert t.nonfinite_actions == 1 and t.first_failure["reason"] == "non-finite action"
        assert _first_diff(np.array([np.inf, 0.0]), np.array([np.inf, 1.0]))["index"] in (0, 1)


def test_bit_identity_reports_the_float32_values_it_compared():
    obs, k = np.zeros((2, 2), np.float32), np.array([0, 1])
    host = np.array([[0.1, 0.2], [0.3, 0.4]])  # float64, not float32 values
    backend = host.copy()
    backend[1, 1] = 0.7
    b = BitIdentity()
    b.fold("probes", {}, obs, k, host, k, backend)
    f = b.first_difference
    assert (f["step"], f["action_index"]) == (1, 1)
    assert f["host_c_action"] == float(np.float32(0.4)) and f["backend_action"] == float(np.float32(0.7))
