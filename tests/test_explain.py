"""`hcexport explain`: exact tables, recountable usage figures, valid pictures, a safe card.

Every test runs real dm_control episodes, kept short (max_steps) so the file stays fast.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import re
import shutil
import subprocess
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimage

from hcexport.commands.compile import compile_file, compile_policy
from hcexport.commands.explain import run as explain
from hcexport.errors import BadInput
from hcexport.formats import artifact, checkpoint
from hcexport.formats.checkpoint import to_policy
from hcexport.resources import examples_dir
from hcexport.sim import envs

from factories import random_checkpoint

PICTURES = ("coefficients.png", "subpolicies.png", "sequence.png", "transitions.png", "states.png")
HOSTILE = [
    "<script>alert(1)</script>",
    '"><img src=x onerror=alert(1)>',
    "{{ 7*7 }} $\\bad{x}$ {% if 1 %}x{% endif %}",  # '$..$' would be (broken) mathtext
    "</td></tr>\u202eevil\u202c \U0001F600 $\\frac{1}{0}$\nnext",
    "&" + "x" * 10_000,
]
HOSTILE_ACTION = "</th><script>b()</script>\u202e"


def _policy(path: Path):
    return to_policy(checkpoint.load(path))


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    """One explanation of a random cartpole_swingup checkpoint, shared by the read-only tests."""
    d = tmp_path_factory.mktemp("cartpole")
    model = random_checkpoint(d / "model.pt", obs_dim=5, act_dim=1, gate_hidden=(32, 32), seed=3)
    summary = explain.run(model, d / "out", episodes=2, seed=1, max_steps=200)
    return model, d / "out", summary


def _rows(out: Path) -> list[list[str]]:
    with open(out / "coefficients.csv", newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


def _check_csv(out: Path, policy, share=None) -> None:
    rows = _rows(out)
    assert rows[0] == ["subpolicy", "action", *map(explain.csv_text, policy.feature_names), "bias", "step_share"]
    d, a, n = policy.coefficients.shape
    assert len(rows) == 1 + d * a
    for row in rows[1:]:
        i, j = int(row[0][1:]), [explain.csv_text(x) for x in policy.action_names].index(row[1])
        got = np.array([float(v) for v in row[2:2 + n]], np.float64)
        # parsed as float64 the values are exactly the float32 ones; parsed as float32, too
        assert np.array_equal(got, policy.coefficients[i, j].astype(np.float64))
        got32 = np.array([np.float32(v) for v in row[2:2 + n]], np.float32)
        assert np.array_equal(got32.view(np.uint32), policy.coefficients[i, j].view(np.uint32)), (i, j)
        assert np.float32(row[2 + n]).view(np.uint32) == policy.bias[j].view(np.uint32)
        if share is not None:
            assert float(row[3 + n]) == share[i]


def test_csv_is_the_exact_float32_coefficients(cartpole):
    model, out, summary = cartpole
    _check_csv(out, _policy(model), summary["usage"]["share_per_subpolicy"])
    md = (out / "coefficients.md").read_text("utf-8")
    policy = _policy(model)
    assert md.count("\n| B") == policy.num_subpolicies * policy.act_dim
    assert f"{float(policy.coefficients[0, 0, 0]):.9g}" in md


def test_usage_recounts_from_the_episode_log(cartpole):
    model, out, summary = cartpole
    policy, use = _policy(model), summary["usage"]
    assert json.loads((out / "usage.json").read_text("utf-8"))["steps_per_subpolicy"] == use["steps_per_subpolicy"]
    log = np.load(out / "episodes.npz", allow_pickle=False)
    ks = [log[f"k_{e}"] for e in range(2)]
    assert [len(k) for k in ks] == use["episode_steps"] == [200, 200]
    counts = [sum(int((k == i).sum()) for k in ks) for i in range(policy.num_subpolicies)]
    assert counts == use["steps_per_subpolicy"]
    assert use["share_per_subpolicy"] == [c / 400 for c in counts]
    assert use["dead_subpolicies"] == [i for i, c in enumerate(counts) if c == 0]
    runs = []  # an independent loop, runs never crossing an episode boundary
    for k in ks:
        length = 1
        for t in range(1, len(k) + 1):
            if t == len(k) or k[t] != k[t - 1]:
                runs.append((int(k[t - 1]), length))
                length = 1
            else:
                length += 1
    assert use["runs"] == len(runs)
    assert use["mean_run_length"] == pytest.approx(400 / len(runs))
    for s in use["subpolicies"]:
        mine = [n for v, n in runs if v == s["index"]]
        assert s["mean_run_length"] == (pytest.approx(np.mean(mine)) if mine else None)
    sat = 0
    for e, k in enumerate(ks):
        obs = log[f"obs_{e}"].astype(np.float64)
        for t in range(len(k)):
            pre = policy.coefficients[k[t]].astype(np.float64) @ obs[t] + policy.bias
            sat += bool(np.any(np.abs(pre) > 3.0))
    assert use["saturated_share"] == pytest.approx(sat / 400)
    assert use["returns"] == pytest.approx([float(log[f"rewards_{e}"].sum()) for e in range(2)])
    assert sum(map(sum, use["transitions"])) == 398


def _check_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    img = mpimage.imread(path)
    assert img.shape[0] > 250 and img.shape[1] > 400, (path, img.shape)
    assert len(np.unique(img.reshape(-1, img.shape[-1])[::7], axis=0)) > 20, f"{path} looks blank"


def test_every_picture_is_a_real_png(cartpole):
    _, out, summary = cartpole
    for name in PICTURES:
        _check_png(out / name)
    assert summary["figures"]["states.png"]["mode"] == "phase"
    assert sorted(summary["files"]) == sorted([*PICTURES, "coefficients.csv", "coefficients.md", "usage.json",
                                               "episodes.npz", "card.html"])


class _Tags(HTMLParser):
    """Every element and attribute as a browser's tokenizer sees them."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def _check_card(out: Path) -> str:
    text = (out / "card.html").read_text("utf-8")
    assert "http://" not in text and "https://" not in text
    parser = _Tags()
    parser.feed(text)
    names = {t for t, _ in parser.tags}
    assert not names & {"script", "link", "iframe", "object", "embed", "base", "form", "svg"}, names
    assert not [a for _, attrs in parser.tags for a in attrs if a.startswith("on") or a in ("href", "srcset")]
    srcs = [attrs["src"] for t, attrs in parser.tags if "src" in attrs]
    assert [t for t, attrs in parser.tags if "src" in attrs] == ["img"] * len(PICTURES)
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    for name in PICTURES:  # each picture is embedded, byte for byte
        assert "data:image/png;base64," + base64.b64encode((out / name).read_bytes()).decode() in srcs
    assert not re.search(r"<(script|link|iframe|object|embed)\b", text, flags=re.IGNORECASE)
    return text


def test_card_holds_the_table_and_every_picture(cartpole):
    model, out, _ = cartpole
    text = _check_card(out)
    policy = _policy(model)
    table = text[text.index('<table class="grid coef'):]
    for f in policy.feature_names:
        assert f"{f}</th>" in table
    for i in range(policy.num_subpolicies):
        assert f"B{i}</td>" in table
    assert policy.source_sha256 in text


def test_hostile_names_are_escaped_and_kept_exact(tmp_path):
    model = random_checkpoint(tmp_path / "m.pt", gate_hidden=(16,), seed=5, feature_names=HOSTILE,
                              action_names=[HOSTILE_ACTION])
    explain.run(model, tmp_path / "out", episodes=1, max_steps=40)
    out = tmp_path / "out"
    text = _check_card(out)
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "&lt;/th&gt;&lt;script&gt;b()&lt;/script&gt;" in text
    assert "onerror=alert(1)&gt;" in text and "<img src=x" not in text
    assert "{{ 7*7 }}" in text
    assert "\u202e" not in text and "[U+202E]" in text
    assert html.escape("&" + "x" * 10_000) in text
    rows = _rows(out)
    assert rows[0][2:7] == HOSTILE and rows[1][1] == HOSTILE_ACTION
    assert "<script" not in (out / "coefficients.md").read_text("utf-8")
    for name in PICTURES:
        _check_png(out / name)


FORMULAS = ["=cmd|' /C calc'!A0", "@SUM(1)", "+1+1", "-2+3", "\tx=1"]


def test_names_that_start_a_spreadsheet_formula_are_made_inert(tmp_path):
    """D9: a cell that begins with = + - @ TAB or CR is read as a formula; such names get a
    leading apostrophe (OWASP), while every number, negative ones included, is written as is."""
    model = random_checkpoint(tmp_path / "m.pt", gate_hidden=(16,), seed=5, feature_names=FORMULAS,
                              action_names=["\rpush"])
    explain.run(model, tmp_path / "out", episodes=1, max_steps=20)
    rows = _rows(tmp_path / "out")
    assert rows[0][2:7] == ["'" + f for f in FORMULAS] and rows[1][1] == "'\rpush"
    cells = [c for row in rows[1:] for c in row[2:]]
    assert any(c.startswith("-") for c in cells)  # negative coefficients stay numbers
    assert all(not c.startswith(explain.FORMULA_START) or float(c) == float(c) for c in cells)
    _check_csv(tmp_path / "out", _policy(model))
    # a name that merely contains such a character is left alone
    assert explain.csv_text("a=b") == "a=b" and explain.csv_text("pole angle") == "pole angle"


def test_six_actions_walker(tmp_path):
    spec = envs.spec("walker_walk")
    model = random_checkpoint(tmp_path / "w.pt", obs_dim=24, act_dim=6, gate_hidden=(32,), seed=2, env="walker_walk")
    summary = explain.run(model, tmp_path / "out", episodes=1, max_steps=60)
    policy = _policy(model)
    assert policy.feature_names == spec.feature_names
    assert summary["figures"]["coefficients.png"]["panels"] == 6
    assert summary["figures"]["subpolicies.png"]["panels"] == 6
    assert summary["figures"]["states.png"]["mode"] == "pca"
    _check_csv(tmp_path / "out", policy)
    for name in PICTURES:
        _check_png(tmp_path / "out" / name)


@pytest.mark.parametrize("target", ["onnx", "c"])
def test_an_artifact_is_explained_through_what_it_deploys(tmp_path, cartpole, target):
    model = cartpole[0]
    compile_policy(_policy(model), tmp_path / "art", target=target)
    summary = explain.run(tmp_path / "art", tmp_path / "out", episodes=1, max_steps=50)
    assert summary["backend"] == target
    # a float artifact's explanation has no int8 part: no "quant" key, no integer table
    assert "quant" not in summary and "quant" not in json.loads((tmp_path / "out" / "usage.json").read_text())
    assert "coefficients_q.csv" not in summary["files"]
    assert "int8" not in (tmp_path / "out" / "card.html").read_text()
    art = artifact.load(tmp_path / "art")
    _check_csv(tmp_path / "out", art.policy)
    assert summary["source_sha256"] == checkpoint.load(model).sha256
    if target == "onnx":
        with pytest.raises(BadInput, match="no torch actor"):
            explain.run(tmp_path / "art", tmp_path / "out2", backend="torch", max_steps=5)
        with pytest.raises(BadInput, match="holds no C"):
            explain.run(tmp_path / "art", tmp_path / "out2", backend="c", max_steps=5)
        assert not (tmp_path / "out2").exists()
    # the deployed policy chooses what the checkpoint chose (this random gate has no near-tie)
    explain.run(model, tmp_path / "out_torch", episodes=1, max_steps=50)
    assert np.array_equal(np.load(tmp_path / "out" / "episodes.npz")["k_0"],
                          np.load(tmp_path / "out_torch" / "episodes.npz")["k_0"])


def test_bad_inputs_leave_no_folder(tmp_path, cartpole):
    model = cartpole[0]
    out = tmp_path / "out"
    with pytest.raises(BadInput, match="no such file"):
        explain.run(tmp_path / "missing.pt", out)
    with pytest.raises(BadInput, match="walker_walk has 24 features") as e:
        explain.run(model, out, env="walker_walk", max_steps=5)
    assert "\n" not in str(e.value)
    with pytest.raises(BadInput, match="unknown task"):
        explain.run(model, out, env="cartpole_swingupp")
    with pytest.raises(BadInput, match="episodes"):
        explain.run(model, out, episodes=0)
    with pytest.raises(BadInput, match="overlap"):
        explain.run(model, model.parent, force=True)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]
    out.mkdir()
    (out / "keep").write_text("x")
    with pytest.raises(BadInput, match="already exists"):
        explain.run(model, out, max_steps=5)
    assert (out / "keep").exists()
    explain.run(model, out, episodes=1, max_steps=5, force=True)
    assert (out / "card.html").exists() and not (out / "keep").exists()


def test_card_renders_in_headless_chromium(cartpole, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    assert chromium, "chromium is needed by this test: bash scripts/setup.sh --dev installs it"
    shot = tmp_path / "card.png"
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                        "--disable-background-networking", "--disable-component-update", "--disable-sync",
                        f"--user-data-dir={profile}", f"--screenshot={shot}", "--window-size=1280,3000",
                        (cartpole[1] / "card.html").resolve().as_uri()],
                       check=True, capture_output=True, timeout=60)
    _check_png(shot)
    img = mpimage.imread(shot)
    assert img.shape[:2] == (3000, 1280)


def test_bundled_cartpole_controller(tmp_path):
    """The trained controller shipped in examples/: it swings up with several sub-policies."""
    model = examples_dir() / "cartpole_swingup_hc8.pt"
    assert model.is_file(), f"{model} is missing: copy the trained controller into examples/"
    summary = explain.run(model, tmp_path / "out", episodes=1, max_steps=300)
    use = summary["usage"]
    assert summary["backend"] == "torch" and summary["figures"]["states.png"]["mode"] == "phase"
    assert use["distinct_subpolicies"] >= 2 and use["mean_run_length"] > 2
    assert use["returns"][0] > 20
    _check_card(tmp_path / "out")
    rows = _rows(tmp_path / "out")
    assert rows[0][2:7] == list(envs.spec("cartpole_swingup").feature_names)


def test_bundled_walker_controller_through_its_c(tmp_path):
    """The 6-action controller shipped in examples/, compiled, explained through the C it deploys."""
    compile_file(examples_dir() / "walker_walk_hc8.pt", tmp_path / "art")
    summary = explain.run(tmp_path / "art", tmp_path / "out", episodes=1, max_steps=200)
    assert summary["backend"] == "c" and summary["figures"]["coefficients.png"]["panels"] == 6
    assert summary["usage"]["steps"] == 200
    _check_csv(tmp_path / "out", artifact.load(tmp_path / "art").policy)
    _check_card(tmp_path / "out")
