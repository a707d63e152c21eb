"""The benchmark suite on the CPU: ``python -m bench all`` at tiny sizes writes JSON, markdown and PNG that parse and
agree with each other; and the harness's pieces (failure handling, error check, targets, GPU case budget) in-process.

The CLI runs with ``TRITON_INTERPRET=0``: the Triton backends are then unavailable and must be recorded as skipped
with the library's reason, and ``auto`` resolves to the reference backend (the Triton kernels have their own tests;
timing them under the interpreter would only make this one slow).
"""

import copy
import json
import math
import os
import pathlib
import subprocess
import sys

import pytest
import torch

from bench import cases, harness

ROOT = pathlib.Path(__file__).resolve().parents[1]
VS = (16, 32)


#: The tests of one ``python -m bench all`` run (the ``results`` fixture, a minute of CPU): under pytest-xdist's
#: ``--dist loadgroup`` they share one worker, so that the run is made once.
BENCH_RUN = pytest.mark.xdist_group("bench-all-cpu")


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    env = dict(os.environ, TRITON_INTERPRET="0")
    proc = subprocess.run([sys.executable, "-m", "bench", "all", "--device", "cpu", "--V", ",".join(map(str, VS)),
                           "--dtype", "bf16", "--reps", "1", "--skip", "compile", "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert "leaked" not in proc.stderr, proc.stderr[-4000:]     # no nanobind leak report at exit
    docs = {s: json.loads((out / f"{s}.json").read_text()) for s in cases.SUITES}
    return out, docs, proc.stdout


@BENCH_RUN
@pytest.mark.slow
def test_every_suite_writes_json_markdown_and_png(results):
    import matplotlib.image

    out, docs, _ = results
    for suite, doc in docs.items():
        assert doc["suite"] == suite and doc["records"], suite
        assert set(doc["ceilings"]) == {"gemm_bf16_tflops", "gemm_tf32_tflops", "gemm_fp32_tflops", "copy_gbps"}
        assert all(v > 0 for v in doc["ceilings"].values())
        for r in doc["records"]:
            assert list(r) == list(harness.RECORD_FIELDS)
            assert r["gpu"] == "cpu" and r["torch"] == torch.__version__ and r["commit"]
        md = (out / f"{suite}.md").read_text()
        rows = [line for line in md.splitlines() if line.startswith(f"| {doc['records'][0]['op']} |")]
        assert len(rows) >= len(doc["records"]), suite       # one row per record (+ speed-up rows)
        img = matplotlib.image.imread(str(out / f"{suite}.png"))
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_records_say_which_kernel_environment_variables_were_set(monkeypatch):
    """A run with ANIFORMER_KERNELS_BACKEND set says so in every record and in both tables, so an A/B
    of two such runs cannot be confused; unset, kernel_env is None and the tables say nothing."""
    for name in harness.KERNEL_ENV:
        monkeypatch.delenv(name, raising=False)
    plain = harness.environment(torch.device("cpu"))
    assert plain["kernel_env"] is None
    monkeypatch.setenv("ANIFORMER_KERNELS_BACKEND", "")      # set but empty: not a request
    assert harness.environment(torch.device("cpu"))["kernel_env"] is None
    monkeypatch.setenv("ANIFORMER_KERNELS_BACKEND", " reference ")
    env = harness.environment(torch.device("cpu"))
    assert env["kernel_env"] == "ANIFORMER_KERNELS_BACKEND=reference"
    rec = harness.new_record(env, suite="model", op="aniformer", impl="lib-auto", kind="library", dtype="bf16",
                             B=2, T=3, V=16, C=32, status="ok", ms=1.0, ms_per_frame=1.0 / 6, **{"pass": "infer"})
    assert rec["kernel_env"] == "ANIFORMER_KERNELS_BACKEND=reference"
    assert "with `ANIFORMER_KERNELS_BACKEND=reference`" in harness.markdown("model", [rec], env, {"copy_gbps": 1.0})
    assert "with `ANIFORMER_KERNELS_BACKEND=reference`" in harness.summary_markdown([rec], env)
    assert "ANIFORMER" not in harness.markdown("model", [dict(rec, kernel_env=None)], plain, {"copy_gbps": 1.0})


@BENCH_RUN
@pytest.mark.slow
def test_the_headline_table_has_one_row_per_model_case(results):
    out, docs, _ = results
    rows = [line for line in (out / "summary.md").read_text().splitlines()
            if line.startswith(("| inference |", "| training step |"))]
    assert len(rows) == 2 * len(VS)                                   # model + train suites, one dtype and B
    plain = {(r["pass"], r["V"]): r for s in ("model", "train") for r in docs[s]["records"] if r["impl"] == "plain"}
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        ps = "infer" if cells[0] == "inference" else "train"
        assert float(cells[5]) == pytest.approx(plain[(ps, int(cells[4]))]["ms_per_frame"], rel=1e-2)


@BENCH_RUN
@pytest.mark.slow
def test_records_cover_the_cases_and_are_consistent(results):
    _, docs, _ = results
    for suite, doc in docs.items():
        recs = doc["records"]
        assert {r["V"] for r in recs} == set(VS)
        assert {r["pass"] for r in recs} == set(cases._passes(suite))
        for r in recs:
            assert r["status"] in ("ok", "skipped", "OOM", "error"), r
            assert r["impl"] != "compile"                              # --skip compile
            if r["status"] != "ok":
                assert r["reason"], r
                continue
            frames = r["B"] * r["T"]
            assert r["ms"] > 0 and math.isclose(r["ms_per_frame"], r["ms"] / frames)
            assert r["reps"] >= 1 and r["sets"] >= 2 and r["peak_mib"] is None     # no memory stats on a CPU
            if suite == "attention":
                flops = 4 * frames * r["V"] ** 2 * r["C"] * (3.5 if r["pass"] == "train" else 1)
                assert math.isclose(r["tflops"], flops / (r["ms"] * 1e9), rel_tol=1e-9)
            elif suite == "spadain":
                assert r["gbps"] > 0 and r["tflops"] is None
            else:
                assert r["tflops"] > 0 and r["floor_ms_per_frame"] > 0
            assert math.isclose(r["ceiling_frac"], (r["tflops"] or r["gbps"]) / (
                doc["ceilings"]["copy_gbps"] if suite == "spadain" else doc["ceilings"]["gemm_bf16_tflops"]))


@BENCH_RUN
@pytest.mark.slow
def test_the_harness_own_impls_run_and_match_float64(results):
    _, docs, _ = results
    must_run = {"attention": ("plain", "sdpa-math", "lib-reference", "lib-auto", "lib-auto-cl"),
                "spadain": ("plain", "lib-reference", "lib-auto", "lib-auto-cl"),
                "model": ("plain", "plain-sdpa", "lib-patch", "lib-reference", "lib-auto"),
                "train": ("plain", "plain-sdpa", "lib-patch", "lib-reference", "lib-auto", "lib-auto-ckpt")}
    for suite, names in must_run.items():
        for r in (r for r in docs[suite]["records"] if r["impl"] in names):
            assert r["status"] == "ok", r
            if suite == "train":
                assert r["err"] is None                    # a training step changes the weights it is timed with
            else:
                assert r["err_ok"] is True and r["err"] < harness.err_tolerance(r), r
        assert {r["impl"] for r in docs[suite]["records"]} >= set(names)


@BENCH_RUN
@pytest.mark.slow
def test_unavailable_backends_and_refused_sdpa_are_skipped_with_reasons(results):
    _, docs, _ = results
    for suite, doc in docs.items():
        by_impl = {}
        for r in doc["records"]:
            by_impl.setdefault(r["impl"], []).append(r)
        for r in by_impl["lib-triton"] + by_impl["lib-cuda"]:
            assert r["status"] == "skipped" and r["reason"], r
        assert all("TRITON_INTERPRET" in r["reason"] for r in by_impl["lib-triton"])
        assert all("reference" in r["detail"] for r in by_impl["lib-auto"])    # auto -> reference here
        if suite in ("attention", "spadain"):   # the op suites list the CUDA-graph replay everywhere (skipped here)
            graphed = by_impl.get("lib-auto-graph", []) + by_impl.get("lib-auto-cl-graph", [])
            assert graphed and all(r["status"] == "skipped" and "CUDA" in r["reason"] for r in graphed), suite
            assert len(by_impl["lib-auto-cl-graph"]) == len(by_impl["lib-auto-graph"]), suite
    # On the CPU SDPA's cuDNN backend refuses every case (its flash backend runs contiguous float32 there).
    cudnn = [r for r in docs["attention"]["records"] if r["impl"] == "sdpa-cudnn"]
    assert cudnn and all(r["status"] == "skipped" and "SDPA cudnn" in r["reason"] for r in cudnn)


@pytest.mark.parametrize("suite", ["attention", "spadain"])
def test_channels_last_impls_get_the_same_values_in_the_models_layout(suite):
    """``lib-auto-cl`` and ``lib-auto-cl-graph`` time the op on the model's layout: their input sets hold the
    values of the other impls' sets, the activations (and the output gradient) as (B, C, V) views of (B, V, C)
    memory, and the leaves still require grad; every other impl gets channels-first tensors."""
    case = cases.Case(suite, "train", "fp32", 1, 2, 37, 16)
    wl = cases.WORKLOADS[suite](case, torch.device("cpu"))
    impls = {i.name: i for i in wl.impls(cases.headline([case]))}
    assert impls["lib-auto-cl"].inputs is not None and impls["lib-auto-cl-graph"].inputs is not None
    assert all(i.inputs is None for name, i in impls.items() if "-cl" not in name)
    first, last = wl.make_inputs(1), impls["lib-auto-cl"].inputs(1)
    cl = set(wl.channels_last_tensors) | {len(first) - 1}          # and the output gradient
    assert len(first) == len(last)
    for j, (a, b) in enumerate(zip(first, last)):
        assert torch.equal(a, b) and b.requires_grad == a.requires_grad, j
        assert b.is_leaf, j
        if j in cl:
            assert b.stride(1) == 1 and b.stride(2) == b.shape[1] and a.stride(2) == 1, j
        else:
            assert b.stride() == a.stride(), j
    assert torch.equal(wl.make_inputs(1)[0], first[0])                 # seeded: the same set each time


@BENCH_RUN
@pytest.mark.slow
def test_speedups_are_comparator_over_library(results):
    _, docs, _ = results
    for suite, doc in docs.items():
        recs = {(r["impl"], r["pass"], r["V"]): r for r in doc["records"]}
        rows = [s for s in doc["speedups"] if s["impl"] == "lib-reference" and s["vs"] == "plain"]
        assert len(rows) == len(cases._passes(suite)) * len(VS)     # one dtype, B and C in this run
        for s in rows:
            _, ps, _, _, _, V, _ = s["case"]
            assert math.isclose(s["speedup"], recs[("plain", ps, V)]["ms"] / recs[("lib-reference", ps, V)]["ms"])


# ---------------------------------------------------------------------------------------------- harness in-process

def _record(**kw):
    base = dict(suite="attention", op="vertex_attention", impl="x", kind="comparator", dtype="fp32", B=1, T=2, V=8,
                C=4, **{"pass": "fwd"})
    base.update(kw)
    return harness.new_record({"gpu": "cpu", "torch": torch.__version__, "triton": "-", "commit": "-"}, **base)


def _inputs(i):
    return (torch.randn(4, 4),)


@pytest.mark.parametrize("exc, status", [(torch.cuda.OutOfMemoryError("CUDA out of memory. Tried"), "OOM"),
                                         (RuntimeError("CUBLAS alloc: out of memory"), "OOM"),
                                         (harness.Skip("no kernel for this"), "skipped"),
                                         (ValueError("broken"), "error")])
def test_failures_are_recorded_not_raised(exc, status):
    def build():
        def fn(x):
            raise exc
        return fn
    cfg = harness.TimingConfig.for_device(torch.device("cpu"), 1)
    rec = harness.run_record(_record(), build, _inputs, cfg)
    assert rec["status"] == status and rec["reason"] and rec["ms"] is None


def _cli(monkeypatch, argv, stop_at=None, exc=KeyboardInterrupt):
    """``bench.__main__.main(argv)`` with unit ceilings (no measuring), raising ``exc`` in place of the
    ``stop_at``-th record when given; restores what main() sets for a whole CLI process."""
    import gc

    from bench import __main__ as cli
    real, calls = harness.run_record, []

    def run_record(*args, **kwargs):
        calls.append(1)
        if len(calls) == stop_at:
            raise exc
        return real(*args, **kwargs)
    monkeypatch.setattr(harness, "run_record", run_record)
    monkeypatch.setattr(harness, "measure_ceilings", lambda cfg: {"gemm_bf16_tflops": 1.0, "gemm_tf32_tflops": 1.0,
                                                                  "gemm_fp32_tflops": 1.0, "copy_gbps": 1.0})
    threads = torch.get_num_threads()
    try:
        return cli.main(argv)
    finally:
        torch.set_num_threads(threads)
        gc.unfreeze()


@pytest.mark.parametrize("stop_at", [3, 1])
def test_an_interrupted_run_writes_what_it_timed(stop_at, tmp_path, monkeypatch):
    """Ctrl-C (or ``timeout -s INT``, as bench/device_run.sh stops a step) during the third record: the suite's files
    hold the two records timed before it, the later suites do not run, and the exit status is 130. During the
    first: JSON and markdown without records, and no plot (a plot of no records would crash the run)."""
    rc = _cli(monkeypatch, ["all", "--device", "cpu", "--V", "16", "--dtype", "fp32", "--reps", "1", "--skip",
                            "compile", "--out", str(tmp_path)], stop_at)
    assert rc == 130
    doc = json.loads((tmp_path / "attention.json").read_text())
    recs = doc["records"]
    assert not (tmp_path / "spadain.json").exists()
    assert (tmp_path / "attention.md").exists()
    if stop_at == 1:
        assert recs == [] and not (tmp_path / "attention.png").exists()
        return
    assert len(recs) == 2 and recs[0]["impl"] == "plain" and recs[0]["status"] == "ok" and recs[0]["ms"] > 0
    assert (tmp_path / "attention.png").exists()


def test_a_run_killed_outright_keeps_what_it_timed(tmp_path, monkeypatch):
    """A kill no handler sees (SIGKILL after ``timeout``'s grace, stood in for here by an exception the CLI does not
    catch) during the third record: the suite's JSON already holds the first two, written after each record."""
    class Killed(BaseException):
        pass
    with pytest.raises(Killed):
        _cli(monkeypatch, ["attention", "--device", "cpu", "--V", "16", "--dtype", "fp32", "--reps", "1", "--skip",
                           "compile", "--out", str(tmp_path)], 3, Killed)
    recs = json.loads((tmp_path / "attention.json").read_text())["records"]
    assert len(recs) == 2 and all(r["status"] == "ok" and r["ms"] > 0 for r in recs)
    assert not list(tmp_path.glob("*.tmp"))


def test_without_out_the_results_go_to_the_working_directory(tmp_path, monkeypatch):
    """The default output folder is ./bench-results/<device>/ in the current directory: a run never writes into
    the installed package or its source tree unless --out says so."""
    monkeypatch.chdir(tmp_path)
    rc = _cli(monkeypatch, ["spadain", "--device", "cpu", "--V", "16", "--dtype", "fp32", "--reps", "1", "--only",
                            "plain"])
    assert rc == 0
    assert json.loads((tmp_path / "bench-results" / "cpu" / "spadain.json").read_text())["records"]


def test_an_only_name_that_matches_nothing_is_an_error(tmp_path, monkeypatch, capsys):
    """--only with a name no suite offers (a typo) exits 2 naming it and the offered names, after writing the
    records of the names that did match; a pattern that matches is no error."""
    args = ["spadain", "--device", "cpu", "--V", "16", "--dtype", "fp32", "--reps", "1", "--out", str(tmp_path)]
    assert _cli(monkeypatch, args + ["--only", "plain,lib-aoto"]) == 2
    err = capsys.readouterr().err
    assert "--only lib-aoto" in err and "lib-auto" in err and "plain," not in err.split("(")[0]
    recs = json.loads((tmp_path / "spadain.json").read_text())["records"]
    assert recs and {r["impl"] for r in recs} == {"plain"}
    assert _cli(monkeypatch, args + ["--only", "plain,lib-*"]) == 0


def test_a_wrong_result_is_flagged():
    cfg = harness.TimingConfig.for_device(torch.device("cpu"), 1)
    ref = torch.ones(3)
    good = harness.run_record(_record(), lambda: (lambda x: torch.ones(3)), _inputs, cfg,
                              check=lambda out: harness.relative_error(out, ref), flops=1e3)
    bad = harness.run_record(_record(), lambda: (lambda x: torch.ones(3) * 1.01), _inputs, cfg,
                             check=lambda out: harness.relative_error(out, ref), flops=1e3)
    assert good["status"] == bad["status"] == "ok"
    assert good["err"] == 0 and good["err_ok"] is True
    assert bad["err"] == pytest.approx(0.01) and bad["err_ok"] is False
    assert "WRONG" in harness.markdown("attention", [good, bad], {k: good[k] for k in ("gpu", "torch", "triton",
                                                                                        "commit")}, {})


@pytest.mark.parametrize("where", ["output", "reference"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_nan_or_inf_is_never_within_tolerance(where, value):
    """A NaN anywhere in an output (first element or last) must not vanish from the error (Python's ``max``
    drops a NaN that comes second): the error is infinite and the record says WRONG."""
    for pos in (0, 2):
        bad = torch.ones(3)
        bad[pos] = value
        out, ref = (bad, torch.ones(3, dtype=torch.float64)) if where == "output" else (torch.ones(3), bad.double())
        assert harness.relative_error((torch.ones(2), out), (torch.ones(2), ref)) == math.inf
    cfg = harness.TimingConfig.for_device(torch.device("cpu"), 1)
    nan_out = torch.tensor([1.0, 1.0, float("nan")])
    rec = harness.run_record(_record(), lambda: (lambda x: nan_out), _inputs, cfg,
                             check=lambda out: harness.relative_error(out, torch.ones(3)), flops=1e3)
    assert rec["status"] == "ok" and rec["err"] == math.inf and rec["err_ok"] is False


def test_worst_error_stays_infinite_after_a_nan_or_inf():
    """The running maximum the scripts keep (precision_report, acc_gemm's smoke): a NaN or an infinity, first or
    after finite errors, makes it infinite for good."""
    for bad in (float("nan"), float("inf")):
        worst = 0.0
        for err in (0.1, bad, 0.2):
            worst = harness.worst_error(worst, err)
        assert worst == math.inf
        assert harness.worst_error(harness.worst_error(0.0, bad), 0.3) == math.inf
    assert harness.worst_error(harness.worst_error(0.0, 0.1), 0.05) == 0.1


@pytest.mark.gpu
def test_gpu_graph_replay_peak_counts_the_capture():
    """A replay allocates nothing, so only the capture shows a graph's intermediates: a 64 MiB temporary must be in
    the peak of a graph-replaying impl, and the eager peak of the same call must hold it too."""
    dev = torch.device("cuda")
    mib = 2 ** 20

    def run(x):
        return (x[:, None] * torch.ones(16 * mib // x.numel(), device=dev)).sum(1)   # a 64 MiB float32 temporary

    def inputs(i):
        return (torch.randn(4096, device=dev),)
    cfg = harness.TimingConfig.for_device(dev, 3)
    graphed = harness.run_record(_record(), lambda: cases.GraphedOp(run), inputs, cfg, graph_capture=True)
    eager = harness.run_record(_record(), lambda: run, inputs, cfg)
    assert graphed["status"] == eager["status"] == "ok"
    assert eager["peak_mib"] - eager["base_mib"] >= 64
    assert graphed["peak_mib"] >= eager["peak_mib"] - 1


def test_targets_say_by_how_much_they_are_missed():
    recs = [_record(suite="model", op="aniformer", kind="library", impl="lib-a", dtype="bf16", B=2, T=3, V=6890,
                    status="ok", ms_per_frame=1.5, peak_mib=2048.0),
            _record(suite="model", op="aniformer", kind="library", impl="lib-b", dtype="bf16", B=2, T=3, V=6890,
                    status="ok", ms_per_frame=1.25, peak_mib=4096.0),
            _record(suite="model", op="aniformer", kind="comparator", impl="plain", dtype="bf16", B=2, T=3, V=6890,
                    status="ok", ms_per_frame=0.5, peak_mib=1.0)]
    t = harness.check_targets(recs, [{"what": "x", "match": {"suite": "model", "V": 6890}, "metric": "ms_per_frame",
                                      "bound": 1.0},
                                     {"what": "y", "match": {"suite": "model", "V": 6890}, "metric": "peak_gib",
                                      "bound": 3.0},
                                     {"what": "z", "match": {"suite": "train"}, "metric": "peak_gib", "bound": 3.0}])
    assert (t[0]["impl"], t[0]["met"], t[0]["missed_by"]) == ("lib-b", False, pytest.approx(0.25))
    assert (t[1]["impl"], t[1]["met"], t[1]["value"]) == ("lib-a", True, pytest.approx(2.0))
    assert t[2]["met"] is None


def test_compile_comparator_runs_and_records_its_compile_time():
    case = cases.Case("attention", "fwd", "fp32", 1, 2, 16, 16)
    wl = cases.AttentionWorkload(case, torch.device("cpu"))
    impl = next(i for i in wl.impls(cases.headline([case])) if i.name == "compile")
    rec = _record(impl="compile", V=16, C=16)
    with harness.cpu_threads(1):
        harness.run_record(rec, impl.build, wl.make_inputs, harness.TimingConfig.for_device(torch.device("cpu"), 1),
                           check=wl.check, flops=wl.work()["flops"])
    assert rec["status"] == "ok" and rec["err_ok"] is True, rec
    assert rec["first_call_s"] * 1e3 > 10 * rec["ms"]          # the first call compiled


def test_gpu_default_lists_hold_every_target_case_and_budget_compile():
    gpu = torch.device("cuda")             # only the device type is used: no GPU needed
    lists = {s: cases.build_cases(s, gpu) for s in cases.SUITES}
    for t in cases.TARGETS:
        m = t["match"]
        assert any(all(getattr(c, k if k != "suite" else "suite") == v for k, v in m.items())
                   for c in lists[m["suite"]]), t["what"]
    for s, lst in lists.items():
        assert {c.V for c in lst} == set(cases.GPU_V) and {c.T for c in lst} == {3}
        assert cases.headline(lst)[:2] == (6890, 2)
    assert {c.B for c in lists["model"]} == {1, 2} and {c.C for c in lists["attention"]} == {256, 512, 1024}
    explicit = cases.build_cases("attention", gpu, Vs=[100], dtypes=["fp32"], Cs=[64])
    assert [(c.pass_, c.dtype, c.V, c.C) for c in explicit] == [("fwd", "fp32", 100, 64), ("train", "fp32", 100, 64)]


def test_precision_report_at_tiny_size(tmp_path):
    """bench/precision_report.py on random weights: fp32 at float32 rounding, bf16 visibly coarser, files written."""
    env = dict(os.environ, TRITON_INTERPRET="0")
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "precision_report.py"), "--device", "cpu",
                           "--V", "24", "--width", "16", "--out", str(tmp_path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = {r["policy"]: r for r in json.loads((tmp_path / "precision_random.json").read_text())["rows"]}
    assert set(rows) == {"fp32", "tf32", "bf16"}
    assert rows["fp32"]["rel_max_err"] < 1e-5 < 1e-3 < rows["bf16"]["rel_max_err"] < 0.5
    assert "| bf16 |" in (tmp_path / "precision_random.md").read_text()


def test_precision_report_never_drops_a_nan_batch():
    """A policy whose second batch comes out NaN has an infinite max error, not the first batch's."""
    import importlib
    report = importlib.import_module("bench.precision_report")
    from aniformer.inference import Precision
    batches = [(torch.ones(1, 2, 3, 4), torch.ones(1, 3, 4)), (torch.zeros(1, 2, 3, 4), torch.ones(1, 3, 4))]

    def model64(driving, target):
        return target.double() + 1.0

    def model(driving, target):     # right on the first batch, NaN on the second
        return (target + 1.0) * (float("nan") if driving.sum() == 0 else 1.0)
    errs, _ = report._errors(model, model64, batches, Precision("fp32"), torch.device("cpu"))
    assert errs["rel_max_err"] == math.inf
    errs, _ = report._errors(model, model64, batches[:1], Precision("fp32"), torch.device("cpu"))
    assert errs["rel_max_err"] == 0.0


def test_profile_counts_layout_copies():
    """The cross-cutting layout-copy total matches copy kernels and ops, not GEMMs or norms."""
    import importlib
    prof = importlib.import_module("bench.profile_model")
    for name in ("void at::native::elementwise_kernel<128, 2, at::native::direct_copy_kernel_cuda(at::TensorIter",
                 "void at::native::(anonymous namespace)::CatArrayBatchedCopy<float, unsigned int, 3, 128, 1>",
                 "aten::contiguous", "aten::copy_", "aten::cat"):
        assert prof.COPY.search(name), name
    for name in ("sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x256x64", "_scores_fwd", "aten::bmm",
                 "aten::instance_norm", "aten::catch_all"):
        assert not prof.COPY.search(name), name


def test_profile_breakdown_leaves_out_cupti_marker_kernels():
    """Kernels the profiler lists under CUPTI's own records ("Command Buffer Full") carry no device time: at
    V = 27,554 on the H100 they summed to 26 s per 176 ms step. They are left out of every total and counted."""
    from types import SimpleNamespace as NS
    prof = pytest.importorskip("bench.profile_model")
    op = NS(name="vertex_attention_triton_eager", cpu_parent=None, input_shapes=[[6, 1024, 37]],
            kernels=[NS(name="_pv_fwd", duration=120.0)])
    marker = NS(name="Command Buffer Full", cpu_parent=None, input_shapes=[],
                kernels=[NS(name="_pv_fwd", duration=1.8e7), NS(name="_scores_fwd", duration=7.7e6)])
    again = NS(name="vertex_attention_triton_eager", cpu_parent=None, input_shapes=[[6, 1024, 37]],
               kernels=[NS(name="_pv_fwd", duration=80.0)])
    res = prof.breakdown([op, marker, again], "cuda")
    assert res["us"]["attention"] == 200.0 and sum(res["us"].values()) == 200.0
    assert res["marker_kernels"] == 2
    assert [t["us"] for t in res["top"]] == [200.0]
    assert [(t["us"], t["launches"]) for t in res["top_launches"]] == [(200.0, 2)]   # two launches, one key


@pytest.mark.parametrize("op_pass", ["fwd", "train"])
def test_profile_op_suite_counts_launches(op_pass, tmp_path):
    """``--suite attention`` profiles the op's calls: all their time is attention, and each record counts the
    launches (on the CPU: the ops) per call, more with the backward than without."""
    prof = pytest.importorskip("bench.profile_model")
    recs = prof.main(["--device", "cpu", "--suite", "attention", "--V", "7", "--C", "8", "--batch", "1",
                      "--frames", "2", "--impl", "plain,lib-reference", "--op-pass", op_pass, "--out", str(tmp_path)])
    assert [(r["suite"], r["impl"], r["C"]) for r in recs] == [("attention", "plain", 8),
                                                              ("attention", "lib-reference", 8)]
    for r in recs:
        assert r["kernels"] > 0 and r["us"]["attention"] > 0.5 * r["busy_us"], r
    text = (tmp_path / "profile.md").read_text()
    assert "| attention | lib-reference | 7 | 8 | 2 |" in text
    if op_pass == "train":
        fwd = prof.main(["--device", "cpu", "--suite", "attention", "--V", "7", "--C", "8", "--batch", "1",
                         "--frames", "2", "--impl", "lib-reference", "--op-pass", "fwd"])
        assert recs[1]["kernels"] > fwd[0]["kernels"]


@pytest.mark.slow
def test_profile_breakdown_on_cpu(tmp_path):
    """bench/profile_model.py attributes time to categories: the plain model's bmm/softmax is attention, its
    instance norms are norms, its 1x1 convs (including q/k/v projections) convs, Adam the optimizer. With --host,
    each record also has the host's Python profile: the functions by own time, the model's forward among them."""
    env = dict(os.environ, TRITON_INTERPRET="0")
    proc = subprocess.run([sys.executable, "bench/profile_model.py", "--device", "cpu", "--V", "37", "--C", "16",
                           "--batch", "1", "--frames", "2", "--impl", "plain,lib-reference", "--host",
                           "--out", str(tmp_path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    recs = json.loads((tmp_path / "profile.json").read_text())["records"]
    assert {(r["suite"], r["impl"]) for r in recs} == {(s, i) for s in ("model", "train")
                                                      for i in ("plain", "lib-reference")}
    for r in recs:
        for cat in ("attention", "conv", "norm"):
            assert r["us"][cat] > 0, (r["suite"], r["impl"], cat)
        assert (r["us"]["optimizer"] > 0) == (r["suite"] == "train")
        assert math.isclose(r["busy_us"], sum(r["us"].values()), rel_tol=1e-9)
        assert 0 <= r["copies_us"] <= r["busy_us"]
        for t in r["top"]:
            if t["name"] in ("aten::bmm", "aten::_softmax"):
                assert t["category"] in ("attention", "norm"), t   # norm: our reference SPAdaIN's einsum
            if r["impl"] == "plain" and t["name"] == "aten::bmm":
                assert t["category"] == "attention", t
        host = r["host"]
        own = [t["own_us"] for t in host["top"]]
        assert own == sorted(own, reverse=True) and 0 < sum(own) <= host["host_us"] * (1 + 1e-9), host
        assert max(t["cum_us"] for t in host["top"]) <= host["host_us"] * (1 + 1e-9)
    text = (tmp_path / "profile.md").read_text()
    assert "| model | plain | 37 |" in text and "Host time (cProfile), train lib-reference" in text


def test_seed_spread_summary_math():
    seed_spread = pytest.importorskip("bench.seed_spread")
    runs = {"fp32": {"0": {"a": 10.0, "baseline:a": 50.0}, "1": {"a": 14.0, "baseline:a": 50.0}},
            "bf16": {"0": {"a": 11.0, "baseline:a": 50.0}, "1": {"a": 14.0, "baseline:a": 50.0}}}
    s = seed_spread.summarise(runs, [0, 1])
    assert list(s) == ["a"]
    assert s["a"]["fp32"]["mean"] == pytest.approx(12.0) and s["a"]["fp32"]["std"] == pytest.approx(8 ** 0.5)
    assert s["a"]["same_seed_gap"] == {"bf16": pytest.approx([0.1, 0.0])}
    # fp32 seed 0 against fp32 seed 1 and back: 4 / 14 and 4 / 10; bf16's: 3 / 14 and 4 / 10
    assert s["a"]["other_seed_gap"] == {"fp32": pytest.approx((4 / 14 + 0.4) / 2),
                                        "bf16": pytest.approx((3 / 14 + 0.4) / 2)}
    md = seed_spread.markdown(s, [0, 1], ["fp32", "bf16"])
    assert "| a | 12.00 ± 2.83 (24 %) | 12.50 ± 2.12 (17 %) | 10.0 %, 0.0 % | 4.2 % | 34.3 % | 30.7 % |" in md
    runs["fp64"] = {"0": {"a": 12.0, "baseline:a": 50.0}, "1": {"a": 7.0, "baseline:a": 50.0}}
    s = seed_spread.summarise(runs, [0, 1])
    assert s["a"]["same_seed_gap"] == {"bf16": pytest.approx([0.1, 0.0]), "fp64": pytest.approx([0.2, 0.5])}
    md = seed_spread.markdown(s, [0, 1], ["fp32", "bf16", "fp64"])
    assert "| split | fp32 | bf16 | fp64 | same-seed gaps, bf16 | same-seed gaps, fp64 |" in md
    assert "| gap to another seed, fp32 | gap to another seed, bf16 | gap to another seed, fp64 |" in md
    assert "| 10.0 %, 0.0 % | 20.0 %, 50.0 % | 4.2 % | 20.8 % |" in md        # means 12.5, 9.5 vs 12
    assert s["a"]["mean_gap"] == {"bf16": pytest.approx(0.5 / 12), "fp64": pytest.approx(2.5 / 12)}
    one = seed_spread.markdown(seed_spread.summarise(runs, [0]), [0], ["fp32", "bf16"])
    assert "gap of the means" not in one and "another seed" not in one and one.rstrip().endswith("| 10.0 % |")
    alone = seed_spread.markdown(seed_spread.summarise({"fp32": runs["fp32"]}, [0, 1]), [0, 1], ["fp32"])
    assert "of another seed" in alone and alone.rstrip().endswith("| 12.00 ± 2.83 (24 %) | 34.3 % |")


@pytest.mark.slow
def test_seed_spread_runs_four_paths_at_tiny_size(tmp_path):
    """One seed, four paths at once (--parallel 4), the CLI end to end (on the CPU the bf16 path is bfloat16
    autocast), every checkpoint evaluated on two pair counts: rows per (split, count), one report per count;
    each path trained with its own flags; fp32 trained twice ends bit for bit where it ended (CPU trainings are
    repeatable, so on the CPU fp32-again's gap is 0: a nonzero one on a GPU is the device's own run-to-run floor)."""
    tiny = ["--steps", "2", "--vertices", "200", "--sequence-frames", "8", "--feat-channels", "8",
            "--encoder-channels", "8", "8", "8", "8", "--batch-size", "2", "--pairs-per-epoch", "6",
            "--target-pose", "rest", "--save-every", "10000"]
    root = pathlib.Path(__file__).resolve().parents[1]
    paths = ["fp32", "bf16", "bf16-ref", "fp32-again"]
    r = subprocess.run([sys.executable, "bench/seed_spread.py", "--seeds", "0", "--pairs", "2", "3", "--parallel",
                        "4", "--paths", *paths, "--out", str(tmp_path), "--", *tiny], cwd=root, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads((tmp_path / "seed_spread.json").read_text())
    assert set(report["runs"]) == set(paths) and report["complete"] and report["failed"] == []
    trained = {p: json.loads((tmp_path / f"seed0-{p}" / "eval-2.json").read_text())["config"] for p in paths}
    assert {p: (c["bf16"], c["fp64"], c["backend"]) for p, c in trained.items()} == {
        "fp32": (False, False, "reference"), "bf16": (True, False, "auto"), "bf16-ref": (True, False, "reference"),
        "fp32-again": (False, False, "reference")}
    splits = {k.rsplit(" @", 1)[0] for k in report["summary"]}
    assert set(report["summary"]) == {f"{sp} @{n}" for sp in splits for n in (2, 3)} and len(splits) == 4
    for path in paths:
        for n in (2, 3):
            ev = json.loads((tmp_path / f"seed0-{path}" / f"eval-{n}.json").read_text())
            assert all(s["pairs"] == n for s in ev["splits"].values())
            assert report["runs"][path]["0"][f"seen_motions @{n}"] == ev["splits"]["seen_motions"]["pmd_x1e-4"]
    for split, row in report["summary"].items():
        assert row["fp32"]["std"] is None and [len(row["same_seed_gap"][p]) for p in paths[1:]] == [1, 1, 1]
        assert all(math.isfinite(v) and v > 0 for p in paths for v in row[p]["values"])
        assert row["same_seed_gap"]["fp32-again"] == [0.0], split
    assert any(row["same_seed_gap"]["bf16"] != [0.0] for row in report["summary"].values())
    assert (tmp_path / "seed_spread.md").read_text().startswith("PMD x 1e-4 per split")


def test_seed_spread_reports_failed_runs(tmp_path):
    """A training that fails is named with its log, and with no seed finished on every path the script fails
    instead of writing an empty report."""
    root = pathlib.Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "bench/seed_spread.py", "--seeds", "0", "1", "--parallel", "4", "--out",
                        str(tmp_path), "--", "--steps", "1", "--vertices", "-5"],
                       cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    assert r.stdout.count("FAILED") == 4 and "seed1-bf16.train.log" in r.stdout, r.stdout
    assert "no seed finished on every path" in r.stderr, r.stderr
    assert not (tmp_path / "seed_spread.json").exists()


def test_seed_spread_collects_runs_of_separate_calls(tmp_path):
    """--collect reads the eval reports of runs trained elsewhere (each path in its own folder, one evaluated on
    several counts, one on a single count), takes a report only for the pair count it records, and names what is
    missing."""
    seed_spread = pytest.importorskip("bench.seed_spread")

    def write(folder, name, file, values, pairs):
        run = tmp_path / folder / name
        run.mkdir(parents=True, exist_ok=True)
        splits = {sp: {"pmd_x1e-4": v, "baseline_pmd_x1e-4": 100.0, "pairs": pairs} for sp, v in values.items()}
        (run / file).write_text(json.dumps({"splits": splits}))

    for s, (a, b) in enumerate([(10.0, 11.0), (20.0, 18.0)]):
        write("one", f"seed{s}-fp32", "eval.json", {"x": a, "y": 2 * a}, 64)
        write("two", f"seed{s}-bf16", "eval-64.json", {"x": b, "y": 2 * a}, 64)
        write("two", f"seed{s}-bf16", "eval-1024.json", {"x": 1.0, "y": 1.0}, 1024)
    write("two", "seed0-fp32", "eval.json", {"x": 99.0, "y": 99.0}, 1024)      # another count: skipped
    out = tmp_path / "out"
    assert seed_spread.main(["--collect", str(tmp_path / "two"), str(tmp_path / "one"), "--pairs", "64",
                             "--out", str(out)]) == 0
    report = json.loads((out / "seed_spread.json").read_text())
    assert report["runs"]["fp32"]["0"]["source"] == str(tmp_path / "one" / "seed0-fp32")
    assert report["summary"]["x"]["same_seed_gap"]["bf16"] == pytest.approx([0.1, 0.1])
    assert report["summary"]["y"]["same_seed_gap"]["bf16"] == pytest.approx([0.0, 0.0])
    assert report["summary"]["x"]["fp32"]["mean"] == pytest.approx(15.0)
    md = (out / "seed_spread.md").read_text()
    assert "| x | 15.00 ± 7.07 (47 %) | 14.50 ± 4.95 (34 %) | 10.0 %, 10.0 % |" in md
    with pytest.raises(SystemExit, match="no seed found on every path"):
        seed_spread.main(["--collect", str(tmp_path / "one"), "--pairs", "1024", "--out", str(out / "none")])
    with pytest.raises(SystemExit):
        seed_spread.main(["--collect", str(tmp_path / "one"), "--out", str(out), "--", "--steps", "1"])


@pytest.mark.parametrize("backend", [None, "math"])
def test_sdpa_comparator_matches_the_plain_attention_from_channels_first_views(backend):
    """bench.baselines.sdpa_attention takes channels-first (B, C, V) tensors, also non-contiguous ones, and computes
    the public code's attention (scale 1.0) in SDPA's layout, returned channels-first."""
    from bench import baselines
    g = torch.Generator().manual_seed(0)
    q, k = (torch.randn(2, 37, 16, generator=g, dtype=torch.float64).transpose(1, 2) for _ in range(2))
    v = torch.randn(2, 24, 37, generator=g, dtype=torch.float64)
    out = baselines.sdpa_attention(q, k, v, backend=backend)
    assert out.shape == (2, 24, 37)
    torch.testing.assert_close(out, baselines.plain_attention(q, k, v), rtol=1e-10, atol=1e-12)


def test_plain_model_rows_run_the_package_public_structure_and_its_sdpa_hook():
    """The model suites' plain comparator is aniformer.public_structure.Transformer3D, the model the README patches
    and the tests use; its ``plain-sdpa`` variant (SDPA, scale 1.0, as the attention hook of every block) is within
    float32 rounding of the default bmm-softmax-bmm: its error against the float64 default is no larger than the
    float32 default's own, and it differs from it by about that much."""
    from aniformer import public_structure as pub
    from bench import baselines
    case = cases.Case("model", "infer", "fp32", 2, 3, 40, 32)
    wl = cases.ModelWorkload(case, torch.device("cpu"))
    assert type(wl.master) is pub.Transformer3D and wl.master.Temporal_pos_embed.shape == (1, 3, 32, 40)
    inputs = wl.make_inputs(0)
    with torch.no_grad():
        want = copy.deepcopy(wl.master).double()(*(x.double() for x in inputs))   # the default hook, float64
    plain = wl._plain_build()()
    hooked_wl = wl._plain_build(attention=baselines.sdpa_attention)
    got_plain, got_sdpa = plain(*inputs), hooked_wl()(*inputs)
    assert got_sdpa.shape == got_plain.shape == (2, 3, 40, 3) and got_sdpa.dtype == torch.float32
    err_plain = (got_plain.double() - want).abs().max().item()
    err_sdpa = (got_sdpa.double() - want).abs().max().item()
    assert 0 < err_plain < 1e-5 * want.abs().max().item()
    assert err_sdpa <= 4 * err_plain
    assert (got_sdpa - got_plain).abs().max().item() <= 4 * err_plain
    model = pub.Transformer3D(num_points=40, bottleneck_size=32, video_len=3, attention=baselines.sdpa_attention)
    assert all(m.attention is baselines.sdpa_attention for m in model.modules() if isinstance(m, pub.AttentionBlock))
    model.load_state_dict(wl.master.state_dict())                       # same keys, same shapes
    with torch.no_grad():
        torch.testing.assert_close(model.double()(*(x.double() for x in inputs)), want, rtol=1e-12, atol=1e-12)


def test_dirty_commit_names_the_files_tree(tmp_path, monkeypatch):
    """A record's commit of a dirty checkout carries the hash of its files' tree: the tree the same files get
    once committed, so a results file maps to its commit even where HEAD lagged behind the files."""
    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", *args],
                              check=True, capture_output=True, text=True).stdout.strip()
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-qm", "one")
    monkeypatch.setattr(harness, "ROOT", str(tmp_path))
    clean = harness._commit()
    assert clean == git("rev-parse", "--short=12", "HEAD")
    (tmp_path / "a.py").write_text("x = 2\n")
    (tmp_path / "b.py").write_text("y = 3\n")     # untracked, not ignored: sent to the device too
    dirty = harness._commit()
    git("add", "-A")
    git("commit", "-qm", "two")
    assert dirty == f"{clean}-dirty (tree {git('log', '-1', '--format=%T')[:12]})", dirty


def _split_by_v(doc, tmp_path):
    """``doc`` (a suite's JSON) cut into one file per V, as separate `python -m bench` invocations write them."""
    paths = []
    for v in sorted({r["V"] for r in doc["records"]}):
        part = dict(doc, records=[r for r in doc["records"] if r["V"] == v])
        d = tmp_path / f"{doc['suite']}-V{v}"
        d.mkdir()
        (d / f"{doc['suite']}.json").write_text(json.dumps(part))
        paths.append(d)
    return paths


@BENCH_RUN
@pytest.mark.slow
def test_merge_puts_separate_runs_back_into_one_suite(results, tmp_path):
    """bench/merge.py on the model and train suites cut into one run per V gives back every record (in case
    order), a summary row per model case, and a plot; the files are found under the folders given."""
    import matplotlib.image

    from bench import merge

    _, docs, _ = results
    runs = [p for s in cases.SUITES for p in _split_by_v(docs[s], tmp_path)]
    out = tmp_path / "merged"
    proc = subprocess.run([sys.executable, "-m", "bench.merge", str(out), *map(str, runs)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for s in cases.SUITES:
        merged = json.loads((out / f"{s}.json").read_text())
        case = [merge._case_order(r) for r in merged["records"]]
        assert sorted(case) == sorted(map(merge._case_order, docs[s]["records"]))
        assert case == sorted(case)                                    # case order, V ascending
        assert sorted(r["impl"] for r in merged["records"]) == sorted(r["impl"] for r in docs[s]["records"])
        assert merged["ceilings"].keys() == docs[s]["ceilings"].keys()
        assert "median over the 2 merged runs" in (out / f"{s}.md").read_text()
        img = matplotlib.image.imread(str(out / f"{s}.png"))
        assert img.ndim == 3 and img.shape[0] > 100
    summary = (out / "summary.md").read_text()
    cases_run = {(r["pass"], r["B"], r["V"]) for s in ("model", "train") for r in docs[s]["records"]
                 if r["op"] == "aniformer"}
    assert len([line for line in summary.splitlines() if line.startswith(("| inference", "| training"))]) \
        == len(cases_run)
    one = next(p for p in runs if p.name.startswith("model-"))
    assert merge.merge(merge.find_results([str(one)]))["model"]["ceilings"] == docs["model"]["ceilings"]


@BENCH_RUN
@pytest.mark.slow
def test_merge_refuses_mixed_code_states_and_twice_timed_cases(results, tmp_path):
    from bench import merge

    _, docs, _ = results
    a, b = _split_by_v(docs["model"], tmp_path)
    other = json.loads((b / "model.json").read_text())
    other["env"]["commit"] = "0123456789ab"
    (b / "model.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match=r"commit '0123456789ab' differs"):
        merge.merge(merge.find_results([str(a), str(b)]))
    with pytest.raises(ValueError, match="was also timed in"):
        merge.merge([str(a / "model.json"), str(a / "model.json")])
    proc = subprocess.run([sys.executable, "-m", "bench.merge", str(tmp_path / "o"), str(tmp_path / "none")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no such file or folder" in proc.stderr
