"""Batched evaluation on several threads: same numbers as one thread, errors surface, safe across fork."""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from lie_estimation import SE2, SE3, SO3, _math

REPO = Path(__file__).resolve().parents[1]
N = _math.CHUNK * (_math.PARALLEL_MIN_CHUNKS + 1) + 123  # enough chunks to go parallel, a ragged last one


@pytest.fixture
def threads():
    before = _math.get_num_threads()

    def use(n: int) -> None:
        _math.set_num_threads(n)

    yield use
    _math.set_num_threads(before)


def _ops(rng: np.random.Generator) -> dict:
    tau3, sig3 = rng.normal(size=(N, 6)), rng.normal(size=(N, 6))
    tau2, sig2 = rng.normal(size=(N, 3)), rng.normal(size=(N, 3))
    pts = rng.normal(size=(N, 3))
    return {
        "SE3.exp": lambda: SE3.exp(tau3).params,
        "SE3.log": lambda: SE3.exp(tau3).log(),
        "SE3.compose": lambda: SE3.exp(tau3).compose(SE3.exp(sig3)).params,
        "SE3.adjoint": lambda: SE3.exp(tau3).adjoint(),
        "SE3.jr": lambda: SE3.jr(tau3),
        "SE3.act": lambda: SE3.exp(tau3).act(pts),
        "SO3.jl_inv": lambda: SO3.jl_inv(tau3[:, 3:]),
        "SE2.compose": lambda: SE2.exp(tau2).compose(SE2.exp(sig2)).params,
        "SE2.rminus": lambda: SE2.exp(tau2).rminus(SE2.exp(sig2)),
    }


def test_several_threads_give_bit_for_bit_the_single_thread_results(threads):
    ops = _ops(np.random.default_rng(7))
    threads(1)
    single = {name: np.array(f()) for name, f in ops.items()}
    threads(3)
    for name, f in ops.items():
        assert np.array_equal(np.array(f()), single[name]), name


def test_an_error_in_a_worker_chunk_reaches_the_caller(threads):
    threads(2)
    x = np.zeros((N, 1))
    # chunk 0 runs first on the caller, then the rest alternate: caller, worker, ... so chunk 2 is a worker's
    x[2 * _math.CHUNK, 0] = 1.0

    where = []

    def kernel(m, v):
        if np.any(v == 1.0):
            where.append(threading.current_thread().name)
            raise ArithmeticError("bad chunk")
        return (v + 1.0,)

    with pytest.raises(ArithmeticError, match="bad chunk"):
        _math.evaluate(kernel, x)
    assert where and where[0].startswith("lie_estimation")


def test_thread_count_is_validated(threads):
    with pytest.raises(ValueError, match=">= 1"):
        threads(0)
    env = dict(os.environ, LIE_ESTIMATION_NUM_THREADS="many", PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-c", "import lie_estimation"], env=env, capture_output=True, text=True)
    assert r.returncode != 0 and "LIE_ESTIMATION_NUM_THREADS must be a positive integer" in r.stderr
    env["LIE_ESTIMATION_NUM_THREADS"] = "1"
    r = subprocess.run([sys.executable, "-c", "from lie_estimation import _math; print(_math.get_num_threads())"],
                       env=env, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "1"


def _child_exp(seed: int) -> float:
    return float(np.abs(SE3.exp(np.random.default_rng(seed).normal(size=(N, 6))).params).sum())


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_forked_child_evaluates_batches_after_the_parent_used_the_pool(threads):
    threads(2)
    expected = _child_exp(3)  # the parent's pool exists now
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply_async(_child_exp, (3,)).get(timeout=60) == expected
