"""The library's Gluon PV kernel (aniformer_kernels/triton/_pv_gluon.py, pv="gluon"), as bench/gluon_pv_probe.py
builds its variants, compiled for sm_90 on the CPU (its GPU check and timing run on the
device): every variant (and each library config with its key range split) builds within the H100's shared memory and
registers, keeps wgmmas in flight (the
library's TMA P_IN_A configs are serialised by ptxas) and has no loop that writes a register an in-flight wgmma
still reads (tests/sass_hazards.py)."""

import importlib.util
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_gluon_pv_probe_builds_for_sm90_without_hazards():
    import triton
    if importlib.util.find_spec("triton.experimental.gluon.language.nvidia.hopper") is None:
        pytest.skip(f"triton {triton.__version__} has no Gluon for Hopper")
    if not os.path.exists(os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "ptxas")):
        pytest.skip("this triton has no bundled ptxas (sm_90 compiles need it)")
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}   # Gluon has no interpreter
    env.setdefault("TRITON_DEFAULT_FP_FUSION", "1")
    r = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "gluon_pv_probe.py"), "--compile-only"],
                       capture_output=True, text=True, env=env, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    recs = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    sys.path.insert(0, os.path.join(ROOT, "bench"))
    import gluon_pv_probe as probe
    from aniformer_kernels.triton import _pv_gluon
    assert len(recs) == len(probe.VARIANTS) + len(_pv_gluon.CONFIGS) * len(probe.SPLITS), r.stdout
    assert {r["split"] for r in recs} == {1, *probe.SPLITS}
    for rec in recs:
        unroll = rec["unroll"]
        assert rec["wgmma_hazards"] == 0, rec
        assert rec["spill_bytes"] == 0 and rec["shared"] <= 227 * 1024, rec
        # one 64-key step is four m64n256k16 wgmmas; with two or more steps per iteration two steps overlap
        assert rec["wgmma_in_flight"] == (4 if unroll == 1 else 8), rec
