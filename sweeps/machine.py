"""What machine a run ran on, as far as its numbers depend on it: CPU model, vector ISA, XLA flags.

XLA compiles a CPU program for the host's vector instruction set (AVX-512, AVX2 + FMA, ...), and
fused multiply-adds round differently from a multiply then an add: one program gives other float32
bits on another ISA, and training amplifies them. So a run is bitwise repeatable on the same CPU
model with the same XLA flags, and agrees only in distribution elsewhere (`sweeps.reproduce`).
MuJoCo's C physics and the FFI handlers (built without host-specific flags) are the same code on
any x86-64 host.
"""

from __future__ import annotations

import os
import platform

# the instruction-set extensions that change what XLA's CPU code computes or how it rounds
ISA_FLAGS = (
    "sse4_2",
    "avx",
    "avx2",
    "fma",
    "f16c",
    "avx512f",
    "avx512dq",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "amx_tile",
)
ISA_CAP_FLAG = "--xla_cpu_max_isa"  # XLA's cap on the ISA it compiles for (e.g. =AVX2)
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"  # recorded as `devices` instead
CPUINFO = "/proc/cpuinfo"


def _cpuinfo_field(name: str) -> str | None:
    try:
        with open(CPUINFO) as f:
            for line in f:
                if line.split(":", 1)[0].strip() == name:
                    return line.split(":", 1)[1].strip()
    except OSError:
        return None
    return None


def cpu_model() -> str:
    """`model name` of /proc/cpuinfo (e.g. `AMD EPYC`), else what Python's platform says."""
    return _cpuinfo_field("model name") or platform.processor() or platform.machine()


def isa() -> list[str]:
    """The ISA_FLAGS this CPU has (sorted as ISA_FLAGS), [] where /proc/cpuinfo is not there."""
    have = set((_cpuinfo_field("flags") or "").split())
    return [f for f in ISA_FLAGS if f in have]


def xla_flags() -> str:
    """XLA_FLAGS as the run saw them, less the host device count (the record's `devices`)."""
    return " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(DEVICE_COUNT_FLAG))


def record() -> dict:
    """{cpu, isa, xla_flags, machine}: what a run's platform record says of this machine."""
    return {"cpu": cpu_model(), "isa": isa(), "xla_flags": xla_flags(), "machine": platform.machine()}


def describe(rec: dict) -> str:
    """One machine record in words: `AMD EPYC (avx2, fma; XLA_FLAGS --xla_cpu_max_isa=AVX2)`."""
    isa_text = (
        "ISA not recorded"
        if rec.get("isa") is None
        else ", ".join(f for f in rec["isa"] if f.startswith(("avx", "fma", "amx"))) or "no AVX"
    )
    flags = f"; XLA_FLAGS {rec['xla_flags']}" if rec.get("xla_flags") else ""
    return f"{rec.get('cpu', 'an unrecorded CPU')} ({isa_text}{flags})"


def same_code(trained: dict, here: dict) -> bool:
    """Whether XLA compiles the same CPU code for `here` as it did for `trained` (platform records):
    the same CPU model, ISA extensions (where recorded: older records name the model only) and
    ISA cap. Only then are the two runs' bits comparable."""
    cap = lambda rec: [f for f in (rec.get("xla_flags") or "").split() if f.startswith(ISA_CAP_FLAG)]  # noqa: E731
    return (
        trained.get("cpu") == here.get("cpu")
        and cap(trained) == cap(here)
        and (trained.get("isa") is None or trained.get("isa") == here.get("isa"))
    )
