"""The CPU in a result's provenance: parsed from ``/proc/cpuinfo`` text written by hand, and printed in the
reports' provenance line."""

from __future__ import annotations

import platform

from mcpo_jax.report.provenance import machine, provenance, provenance_text

# Two processors as Linux lists them; only the first one's model and flags are read.
CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9454 48-Core Processor
flags\t\t: fpu sse sse2 ssse3 sse4_1 sse4_2 avx f16c fma avx2 avx512f avx512dq avx512bw

processor\t: 1
model name\t: something else
flags\t\t: fpu sse sse2
"""


def test_machine_reads_the_model_and_the_widest_vector_extension() -> None:
    assert machine(CPUINFO) == {"arch": platform.machine(), "cpu": "AMD EPYC 9454 48-Core Processor",
                                "simd": "avx512f"}
    avx2 = CPUINFO.replace(" avx512f avx512dq avx512bw", "")
    assert machine(avx2)["simd"] == "avx2"
    # "avx" must match the whole flag, not a prefix of "avx2" or "avx_vnni".
    assert machine("flags : sse4_2 avx_vnni")["simd"] == "sse4_2"
    assert machine("") == {"arch": platform.machine()}


def test_provenance_records_this_machine() -> None:
    host = provenance()["machine"]
    assert host["arch"] == platform.machine()
    assert set(host) <= {"arch", "cpu", "simd"}


def test_provenance_text_names_the_cpu_only_when_recorded() -> None:
    base = {"commit": "abc", "dirty": False, "versions": {"python": "3.11.7", "jax": "0.10.2"}}
    assert provenance_text(base) == "commit abc; python 3.11.7, jax 0.10.2"
    with_cpu = {**base, "machine": {"arch": "x86_64", "cpu": "AMD EPYC", "simd": "avx2"}}
    assert provenance_text(with_cpu) == "commit abc; python 3.11.7, jax 0.10.2; CPU AMD EPYC (avx2)"
    assert provenance_text({**base, "machine": {"arch": "aarch64"}}).endswith("; CPU aarch64")
