"""Thread choice on a shared CPU: every core (or OMP_NUM_THREADS), the passive OpenMP wait set before torch loads."""

from __future__ import annotations

import os
import subprocess
import sys

from cvampose.threads import available_cores, default_threads, prefer_passive_wait


def test_default_is_every_available_core_unless_omp_num_threads_says(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert default_threads() == available_cores() >= 1
    if hasattr(os, "sched_getaffinity"):
        assert available_cores() == len(os.sched_getaffinity(0))
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert default_threads() == 3  # the user's choice, whatever the cores
    for junk in ("0", "-2", "two", ""):  # not a thread count: ignored
        monkeypatch.setenv("OMP_NUM_THREADS", junk)
        assert default_threads() == available_cores()


def test_passive_wait_is_set_before_torch_loads_and_a_users_choice_is_kept():
    code = ("import os, sys; from cvampose.threads import prefer_passive_wait as p; r = p(); "
            "print(r, os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.split() == ["True", "PASSIVE", "False"]
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                         capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "ACTIVE", "False"]
    # torch already loaded here: too late to change the policy, so the environment is left alone
    saved = os.environ.pop("OMP_WAIT_POLICY", None)
    try:
        import torch  # noqa: F401

        prefer_passive_wait()
        assert "OMP_WAIT_POLICY" not in os.environ
    finally:
        if saved is not None:
            os.environ["OMP_WAIT_POLICY"] = saved


def test_bf16_is_native_only_with_the_cpu_flags(tmp_path):
    from cvampose.hardware import cpu_flags, native_bf16

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 avx512f avx512bw\n")
    assert "avx512f" in cpu_flags(info) and not native_bf16("cpu", cpu_flags(info))
    info.write_text("processor\t: 0\nflags\t\t: fpu avx512f amx_bf16 amx_tile\n")
    assert native_bf16("cpu", cpu_flags(info))
    assert cpu_flags(tmp_path / "missing") == set()


def test_the_cpu_model_is_cpuinfos_model_name(tmp_path):
    import platform

    from cvampose.hardware import cpu_model

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\nflags\t: fpu\n")
    assert cpu_model(info) == "AMD EPYC 7B13"
    assert cpu_model(tmp_path / "missing") == (platform.processor() or platform.machine())
