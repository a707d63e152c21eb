"""The library's Gluon PV kernel (aniformer_kernels/triton/_pv_gluon.py, pv="gluon"), as bench/gluon_pv_probe.py
builds its variants, compiled for sm_90 on the CPU (its GPU check and timing run on the
device): every variant (and each library config with its key range split) builds within the H100's shared memory and
registers, keeps wgmmas in flight (the
library's TMA P_IN_A configs are serialised by ptxas) and has no loop that writes a register an in-flight wgmma
still reads (tests/sass_hazards.py). And the parts of bench/pv_plan_ab.py (the step's pick per chunk against every
other pick, timed on a Hopper GPU) that need no GPU."""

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


def test_pv_plan_ab_forces_and_records_every_pick_and_restores_plan():
    """bench/pv_plan_ab.py (its timing needs a Hopper GPU): the candidates at C = 512 are the library's plan and
    both configs with each split, at C = 384 only the 128-channel one; ``picks`` answers the forced pick for every
    chunk, records what each chunk got (the plan's own answer when nothing is forced) and puts plan back, even
    when the forward raises; the table shows every record, OOM included."""
    from aniformer_kernels.triton import _pv_gluon
    from bench import pv_plan_ab as ab

    wide, narrow = _pv_gluon.CONFIGS
    assert ab.candidates(512, (1, 2)) == [None, (wide, 1), (wide, 2), (narrow, 1), (narrow, 2)]
    assert ab.candidates(384, (1, 2)) == [None, (narrow, 1), (narrow, 2)]
    plan = _pv_gluon.plan
    seen = []
    with ab.picks((wide, 2), seen):
        assert _pv_gluon.plan is not plan
        assert _pv_gluon.plan(4224, 512, 132) == (wide, 2) and _pv_gluon.plan(3456, 512, 132) == (wide, 2)
    assert _pv_gluon.plan is plan and seen == [(4224, wide, 2), (3456, wide, 2)]
    seen = []
    with pytest.raises(RuntimeError), ab.picks(None, seen):
        assert _pv_gluon.plan(4224, 512, 132) == plan(4224, 512, 132)
        raise RuntimeError("a forward that fails")
    assert _pv_gluon.plan is plan and seen == [(4224, *plan(4224, 512, 132))]
    ok = {"C": 512, "V": 6890, "pick": {"config": list(wide), "split": 2}, "status": "ok", "ms": 1.2344,
          "tflops": 390.2, "err": 2.5e-3, "chunks": [{"rows": 4224, "config": list(wide), "split": 2}]}
    oom = {"C": 1024, "V": 27554, "pick": "plan", "status": "OOM"}
    rows = ab.table([ok, oom]).splitlines()
    assert rows[2] == "| 512 | 6890 | 256-ch x 2 | 4224: 256 x 2 | 1.234 | 390 | 2.5e-03 |"
    assert rows[3].startswith("| 1024 | 27554 | plan | OOM |")


def test_pv_plan_ab_says_why_it_cannot_run_without_a_gpu():
    import torch
    if torch.cuda.is_available():
        pytest.skip("a GPU is here: the script would run")
    r = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "pv_plan_ab.py")], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 2 and "needs a CUDA GPU" in r.stderr, r.stderr[-2000:]
