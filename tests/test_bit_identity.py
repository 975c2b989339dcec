"""commands.verify.compare.BitIdentity, the fold behind every "bit-identical" claim (PIL against the
host C, c-int8 against numpy-int8), by its behaviour on small hand-made steps (issue 26: its
mutants survived the end-to-end tests, which fold long identical runs): a step is identical only
when its sub-policy and every action bit (and every logit bit, where both sides have them) agree;
-0.0 is not 0.0; the counts add up per phase; the first difference is the first step of the first
fold that has one, named by its phase, its place, the first differing action element and both
values and bit patterns, and a later difference does not replace it."""

from __future__ import annotations

import numpy as np

from hcexport.commands.verify.compare import BitIdentity


def steps(n: int = 5, a: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, 4)).astype(np.float32)
    k = rng.integers(0, 4, n)
    actions = rng.uniform(-1, 1, (n, a)).astype(np.float32)
    logits = rng.standard_normal((n, 4)).astype(np.float32)
    return obs, k, actions, logits


def test_identical_steps_are_counted_per_phase_and_pass():
    obs, k, actions, logits = steps()
    b = BitIdentity()
    b.fold("open_loop", {"episode": 0}, obs, k, actions, k.copy(), actions.copy(), logits, logits.copy())
    b.fold("probes", {"probe_set": "random"}, obs[:2], k[:2], actions[:2], k[:2], actions[:2])
    assert (b.steps, b.identical, b.passed, b.first_difference) == (7, 7, True, None)
    assert b.to_json() == {"steps": 7, "identical": 7, "first_difference": None,
                           "by_phase": {"open_loop": {"identical": 5, "steps": 5}, "probes": {"identical": 2, "steps": 2}}}


def test_the_first_difference_is_the_first_step_and_element_with_both_bit_patterns():
    obs, k, actions, logits = steps()
    b = BitIdentity()
    b.fold("open_loop", {"episode": 0}, obs, k, actions, k, actions)
    other = actions.copy()
    other[3, 2] = np.nextafter(other[3, 2], np.float32(2))  # one ulp, the last element of step 3
    other[4, 0] = -other[4, 0]
    b.fold("closed_loop", {"episode": 1}, obs, k, actions, k, other)
    assert (b.steps, b.identical, b.passed) == (10, 8, False)
    bits = lambda v: f"{int(np.float32(v).view(np.uint32)):#010x}"  # noqa: E731
    assert b.first_difference == {
        "episode": 1, "phase": "closed_loop", "step": 3, "observation": [float(v) for v in obs[3]],
        "host_c_subpolicy": int(k[3]), "backend_subpolicy": int(k[3]), "action_index": 2,
        "host_c_action": float(actions[3, 2]), "backend_action": float(other[3, 2]),
        "host_c_bits": bits(actions[3, 2]), "backend_bits": bits(other[3, 2])}
    first = dict(b.first_difference)
    b.fold("probes", {"probe_set": "boundary"}, obs, k, actions, k + 1, actions)
    assert b.first_difference == first and b.to_json()["by_phase"]["probes"] == {"identical": 0, "steps": 5}


def test_a_sub_policy_alone_differing_is_a_difference_at_element_0():
    obs, k, actions, _ = steps()
    other = k.copy()
    other[1] = (k[1] + 1) % 4
    b = BitIdentity()
    b.fold("forced", {"forced_subpolicy": 2}, obs, k, actions, other, actions)
    f = b.first_difference
    assert (b.identical, f["step"], f["action_index"], f["host_c_subpolicy"], f["backend_subpolicy"]) == \
        (4, 1, 0, int(k[1]), int(other[1]))
    assert f["forced_subpolicy"] == 2 and f["host_c_bits"] == f["backend_bits"]


def test_negative_zero_is_not_zero_and_logits_count_only_when_both_sides_have_them():
    obs, k, actions, logits = steps(n=3)
    zero, neg = actions.copy(), actions.copy()
    zero[0, 1], neg[0, 1] = 0.0, -0.0
    b = BitIdentity()
    b.fold("open_loop", {}, obs, k, zero, k, neg)
    assert b.identical == 2 and b.first_difference["host_c_bits"] == "0x00000000" and \
        b.first_difference["backend_bits"] == "0x80000000"
    off = logits.copy()
    off[2, 3] = np.nextafter(off[2, 3], np.float32(9))
    c = BitIdentity()
    c.fold("probes", {}, obs, k, actions, k, actions, logits, off)
    assert (c.identical, c.first_difference["step"], c.first_difference["action_index"]) == (2, 2, 0)
    d = BitIdentity()
    d.fold("probes", {}, obs, k, actions, k, actions, None, off)  # the host gave no logits
    d.fold("probes", {}, obs, k, actions, k, actions, logits, None)
    assert d.passed and d.identical == 6
