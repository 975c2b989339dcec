"""verify's episodes in worker processes: the report is the same for any number of workers,
planted faults are caught the same way, and a worker that dies is one line, not a hang."""

import dataclasses
import os
import signal

import pytest

from hcexport.commands.verify import run as verify
from hcexport.commands.verify.run import VerifyOptions
from hcexport.errors import BadInput, VerificationFailed

from factories import random_checkpoint


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return random_checkpoint(tmp_path_factory.mktemp("m") / "cartpole_random.pt", seed=3)


def untimed(value):
    """The report without its timings (every key that ends in 'seconds'), which vary run to run."""
    if isinstance(value, dict):
        return {k: untimed(v) for k, v in value.items() if not str(k).endswith("seconds")}
    if isinstance(value, list):
        return [untimed(v) for v in value]
    return value


def report(model, workers, episodes=2, max_steps=100, **kw):
    opts = VerifyOptions(env="cartpole_swingup", model=model, episodes=episodes, max_steps=max_steps,
                         backends=("torch", "onnx", "c"), workers=workers, **kw)
    r = verify.run(opts)
    return untimed(r.report), {name: [e.obs.tobytes() + e.actions.tobytes() + e.k.tobytes() for e in eps]
                               for name, eps in r.episodes.items()}


def test_the_report_does_not_depend_on_the_number_of_workers(model):
    one, eps_one = report(model, 1, episodes=3)
    assert one["passed"] and one["steps"] == 300
    other, eps_other = report(model, 2, episodes=3)  # 2 seeds in one worker, 1 in the other
    assert other == one
    assert eps_other == eps_one, "the episodes differ"


def test_with_reachability_verdicts_too():
    """The bundled cartpole has training ranges and reachability verdicts (computed while the
    workers step the episodes): the report is still the serial one."""
    from hcexport.commands.verify.run import default_model

    model = default_model("cartpole_swingup")
    one, _ = report(model, 1, episodes=1, max_steps=50)
    two, _ = report(model, 2, episodes=1, max_steps=50)
    assert one["reachability"]["counts"]["reachable"] > 0 and one["passed"]
    assert two == one


def test_a_failed_run_ends_its_workers(model, tmp_path, monkeypatch):
    """The self-test fails while the workers are still stepping episodes: they are ended, not
    waited for (each would write ``done`` after 20 s)."""
    import time

    from hcexport import trusted
    from hcexport.errors import CompileError
    from hcexport.targets.c.build import CPolicy

    started, done = tmp_path / "started", tmp_path / "done"
    parent = os.getpid()
    real = CPolicy.act

    slept: list[int] = []

    def slow(self, obs):
        if os.getpid() != parent and os.getpid() not in slept:  # once in each worker
            slept.append(os.getpid())
            (tmp_path / "started.part").write_text(str(os.getpid()))
            os.replace(tmp_path / "started.part", started)  # whole, or not there: the parent reads it at once
            time.sleep(20)
            done.write_text("waited for")
        return real(self, obs)

    def failing(art, workdir):
        while not started.exists():
            time.sleep(0.01)
        raise CompileError("planted: the self-test failed")

    monkeypatch.setattr(CPolicy, "act", slow)
    monkeypatch.setattr(trusted, "run_selftest", failing)
    with pytest.raises(CompileError, match="planted"):
        report(model, 2)
    assert int(started.read_text()) != parent
    with pytest.raises(ProcessLookupError):
        os.kill(int(started.read_text()), 0)
    assert not done.exists()


def test_a_planted_fault_fails_the_same_way_with_workers(model, monkeypatch):
    from hcexport import trusted
    from hcexport.formats import checkpoint
    from hcexport.sim import contract

    good = checkpoint.to_policy(checkpoint.load(model))
    c = good.coefficients.copy()
    c[:] = -c  # every sub-policy negated: the closed loops and the open loop both see it
    bad = dataclasses.replace(good, sensors=contract.for_policy(good), coefficients=c)
    monkeypatch.setattr(verify, "open_artifact", lambda path, ckpt, reference: trusted.from_policy(bad))
    serial, _ = report(model, 1)
    parallel, _ = report(model, 2)
    assert not serial["passed"] and serial == parallel
    assert serial["backends"]["c"]["first_failure"]["episode"] == 0
    assert serial["backends"]["c"]["returns"] != serial["reference_returns"]


def test_a_worker_that_dies_is_one_line(model, monkeypatch):
    """A backend that kills the process it runs in (as a crashing C library would): verify fails
    naming the seed instead of waiting for an answer that never comes."""
    from hcexport.targets.c.build import CPolicy

    parent = os.getpid()
    real = CPolicy.act

    def crash(self, obs):
        if os.getpid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(self, obs)

    monkeypatch.setattr(CPolicy, "act", crash)
    with pytest.raises(VerificationFailed, match=r"episodes of task seed \d+ died"):
        report(model, 2)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_bad_worker_counts_are_refused(model, bad):
    with pytest.raises(BadInput, match="workers"):
        report(model, bad)


def test_one_blas_thread_sets_and_restores_numpys_blas():
    from hcexport.commands.verify.parallel import _openblas, one_blas_thread

    libs = _openblas()
    if not libs:
        pytest.skip("numpy's BLAS is not OpenBLAS here")
    before = [get() for get, _ in libs]
    with one_blas_thread():
        assert [get() for get, _ in libs] == [1] * len(libs)
    assert [get() for get, _ in libs] == before
