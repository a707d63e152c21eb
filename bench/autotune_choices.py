"""Which configs the Triton autotuner chose, counted over the logs of earlier GPU runs.

device_run.sh sets TRITON_PRINT_AUTOTUNING=1, so every tuning a run made is in its logs ("Triton autotuning for
function F, with key as (...), finished after T s, best config selected: ..."). This counts the choices per
kernel, input dtype and config, so that configs no run ever picked can be found (each costs a compile of a few
seconds per tuning key on every fresh machine).

    python bench/autotune_choices.py [PATH ...]    # default: bench/results; prints "count kernel dtype config"
"""

import argparse
import collections
import pathlib
import re

_ENTRY = re.compile(r"autotuning for function (\w+),\s*with key as \((.*?)\),\s*finished after ([\d.]+)s,\s*"
                    r"best config selected: (.*?);")
_NOISE = re.compile(r", (num_ctas: 1|maxnreg: None|ir_override: None)")


def choices(paths):
    """Counter of (kernel, dtype of the first tensor in the key, config text) over every log file under paths."""
    found = collections.Counter()
    for root in paths:
        root = pathlib.Path(root)
        for f in ([root] if root.is_file() else sorted(root.rglob("*.log"))):
            for fn, key, _, cfg in _ENTRY.findall(f.read_text(errors="replace")):
                dtypes = re.findall(r"torch\.(\w+)", key)
                found[(fn, dtypes[0] if dtypes else "?", _NOISE.sub("", cfg))] += 1
    return found


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", default=[str(pathlib.Path(__file__).parent / "results")])
    ap.add_argument("--kernel", action="append", help="only these kernels (repeatable)")
    args = ap.parse_args()
    for (fn, dt, cfg), n in sorted(choices(args.paths).items()):
        if not args.kernel or fn in args.kernel:
            print(f"{n:4d} {fn} {dt} {cfg}")


if __name__ == "__main__":
    main()
