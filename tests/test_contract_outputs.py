"""The sensor contract and the training ranges reach every output whole: NAME.h (comment table
and macros), manifest.json, `hcexport compile`'s printout and the explain card; a policy
whose task gives no contract says "unknown" and tells so in one line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from hcexport.cli import main
from hcexport.sim import contract

from factories import random_checkpoint

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "examples"


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    """{model: (artifact folder, compile's stdout)} for both bundled controllers."""
    out = {}
    root = tmp_path_factory.mktemp("outputs")
    for model in ("cartpole_swingup", "walker_walk"):
        art = root / model
        import contextlib
        import io

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main(["compile", str(EXAMPLES / f"{model}_hc8.pt"), "-o", str(art)]) == 0
        out[model] = (art, buf.getvalue())
    return out


def header_comment(art: Path) -> str:
    text = (art / "hc_policy.h").read_text(encoding="ascii")
    return text[: text.index("*/")]


@pytest.mark.parametrize("model", ["cartpole_swingup", "walker_walk"])
def test_every_feature_and_action_is_in_the_header_whole(compiled, model):
    art, _ = compiled[model]
    c = contract.derive(model)
    head = header_comment(art)
    flat = re.sub(r"\s*\n \*\s*", " ", head)  # the comment's wrapped lines joined
    assert "more chars]" not in head
    for f in c.features:
        assert f"  [{f.unit}]" in head and f.source in flat and f.meaning in flat
    for a in c.actions:
        assert a.drives in flat
    assert "[unknown]" not in head  # every unit of both bundled tasks is derived
    text = (art / "hc_policy.h").read_text(encoding="ascii")
    assert re.search(rf"#define HC_POLICY_CONTROL_PERIOD_S {c.control_period_s!r}f\b", text)
    assert f"#define HC_POLICY_PHYSICS_STEPS_PER_CONTROL {c.physics_steps_per_control}" in text


def test_the_manifest_holds_the_derived_contract_and_the_checkpoints_ranges(compiled):
    art, _ = compiled["cartpole_swingup"]
    m = json.loads((art / "manifest.json").read_text())
    assert m["sensor_contract"] == contract.derive("cartpole_swingup").to_dict()
    r = m["observation_ranges"]
    assert r["source"] == "episodes:20" and r["count"] == 20_000 and r["seed"] == 0
    assert m["range_guard"] == "off" and m["c"]["tanh"] == "builtin"
    for key in ("env", "feature_names", "action_low", "safe_action", "files"):  # the older keys are all kept
        assert key in m


def test_compile_prints_the_contract(compiled):
    _, out = compiled["cartpole_swingup"]
    assert "control period 0.01 s (1 physics step(s) of 0.01 s)" in out
    assert "training ranges: 20000 observations, source episodes:20" in out
    assert re.search(r"obs\[2\] pole_angle_sin\s+1\s+\[-1, 0\.9663\]\s+xmat\[body 'pole_1'\]\[0\]\[2\] \(xz\)", out)
    assert "force = 10 N per unit action" in out and "note:" not in out


def test_a_policy_without_a_contract_or_ranges_says_so(tmp_path, capsys):
    """7 features on cartpole: not the task's observation, so nothing can be derived."""
    ckpt = random_checkpoint(tmp_path / "m.pt", obs_dim=7)
    assert main(["compile", str(ckpt), "-o", str(tmp_path / "art")]) == 0
    out = capsys.readouterr().out
    notes = [line for line in out.splitlines() if line.startswith("note:")]
    assert len(notes) == 2 and "no sensor contract" in notes[0] and "--ranges-from-episodes N" in notes[1]
    head = header_comment(tmp_path / "art")
    assert "Control period: unknown" in head and head.count("[unknown]") == 7 + 1
    text = (tmp_path / "art" / "hc_policy.h").read_text()
    assert "#define HC_POLICY_HAS_SENSOR_CONTRACT 0" in text and "CONTROL_PERIOD_S" not in text.split("*/", 1)[1]
    assert "hc_policy_out_of_range" not in text.split("*/", 1)[1]
    m = json.loads((tmp_path / "art" / "manifest.json").read_text())
    assert m["sensor_contract"] is None and m["observation_ranges"] is None


def test_ranges_from_episodes_are_measured_and_recorded(tmp_path, capsys):
    ckpt = random_checkpoint(tmp_path / "m.pt")
    assert main(["compile", str(ckpt), "-o", str(tmp_path / "art"), "--ranges-from-episodes", "2",
                 "--range-guard", "safe"]) == 0
    out = capsys.readouterr().out
    assert "training ranges: 2000 observations, source episodes:2; range guard on" in out
    m = json.loads((tmp_path / "art" / "manifest.json").read_text())
    assert m["observation_ranges"]["source"] == "episodes:2" and m["range_guard"] == "safe"
    # and verify measures them again and finds them identical
    report = tmp_path / "r.json"
    assert main(["verify", "--env", "cartpole_swingup", "--model", str(ckpt), "--artifact", str(tmp_path / "art"),
                 "--episodes", "1", "--max-steps", "50", "--quiet", "--json", str(report)]) == 0
    r = json.loads(report.read_text())
    assert r["artifact_check"]["training_ranges"] == "measured again (episodes:2, seed 0): identical"


def test_the_explain_card_shows_the_contract(tmp_path):
    out = tmp_path / "explain"
    assert main(["explain", str(EXAMPLES / "cartpole_swingup_hc8.pt"), "-o", str(out), "--episodes", "1",
                 "--max-steps", "50"]) == 0
    html = (out / "card.html").read_text()
    assert "<h2>Sensor contract</h2>" in html and "0.01 s per control step" in html
    assert "qpos[0] (slide joint &#39;slider&#39;)" in html and "20000 observations, source episodes:20" in html
