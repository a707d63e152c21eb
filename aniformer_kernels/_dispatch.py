"""The one place that chooses a backend.

Every op (``vertex_attention``, ``spadain``, ...) has one implementation per backend. A backend module registers
its implementation with :func:`register`, giving

* ``fn``        -- the callable that runs the op (a ``torch.library`` op or a thin wrapper around one),
* ``available`` -- a zero-argument callable: can this backend run at all in this process (package importable,
                   extension built, GPU present)? Its answer is cached.
* ``supports``  -- a callable taking the op's tensor arguments: can this backend run *these* inputs
                   (device, dtype, shape limits)? Returns ``None`` when yes, else a short reason.
* ``priority``  -- higher wins under ``auto``; ties are impossible by construction (a ``ValueError``).
* ``defer``     -- optional, taking the op's tensor arguments: a reason for ``auto`` to pass this backend over for
                   *these* inputs although it can run them (a lower-priority backend was measured faster at this
                   shape), or ``None``. An explicit request ignores it.
* ``describe``  -- optional, taking the op's tensor arguments: what the backend would run for them (its algorithm,
                   how it cuts the work), which :func:`explain` adds to the chosen backend's line.

Selection rules (documented in the README):

* an explicit ``backend=`` argument wins, then the environment variable ``ANIFORMER_KERNELS_BACKEND``,
  then ``"auto"``;
* an explicit backend that cannot run the inputs raises :class:`BackendUnavailableError` naming the reason;
  it never silently falls back;
* ``auto`` takes the highest-priority backend whose ``available()`` and ``supports(...)`` pass and that does not
  ``defer(...)`` (a backend that defers is still taken when nothing else can run the inputs). The reference
  backend supports everything, so ``auto`` always finds one. :func:`explain` says what ``auto`` would choose and
  why the others were passed over.

Adding a backend is one file: define the op, call :func:`register` at import time, and list the module in
``_BACKEND_MODULES``. All of them are imported when the package is imported (never inside a torch.compile
trace), so set ``TRITON_INTERPRET`` and friends before ``import aniformer_kernels``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

from . import config
from .config import ENV_VAR
BACKENDS = ("reference", "triton", "cuda")
_CHOICES = ("auto",) + BACKENDS

# Modules that register implementations when imported. Import failures are recorded, not raised: a backend
# whose module cannot be imported (no triton, no extension) is simply unavailable, and `explain` says why.
_BACKEND_MODULES = (
    "aniformer_kernels.reference.attention",
    "aniformer_kernels.reference.spadain",
    "aniformer_kernels.triton.attention",
    "aniformer_kernels.triton.spadain",
    "aniformer_kernels.cuda.spadain",
)
# Ops: vertex_attention, spadain, and spadain_dual (two SPAdaINs of one x; reference, triton and cuda).


class BackendUnavailableError(RuntimeError):
    """An explicitly requested backend cannot run the given inputs."""


@dataclass(frozen=True)
class Impl:
    op: str
    backend: str
    fn: Callable
    available: Callable[[], Optional[str]]
    supports: Callable[..., Optional[str]]
    priority: int
    defer: Callable[..., Optional[str]]
    #: What this backend would run for the arguments (its algorithm, how it cuts the work), for :func:`explain`.
    describe: Callable[..., Optional[str]] = lambda *a, **k: None


_REGISTRY: Dict[str, Dict[str, Impl]] = {}
_IMPORT_ERRORS: Dict[str, str] = {}
_AVAILABLE_CACHE: Dict[Tuple[str, str], Optional[str]] = {}
_loaded = False


def register(op: str, backend: str, fn: Callable, *, priority: int,
             available: Callable[[], Optional[str]] = lambda: None,
             supports: Callable[..., Optional[str]] = lambda *a, **k: None,
             defer: Callable[..., Optional[str]] = lambda *a, **k: None,
             describe: Callable[..., Optional[str]] = lambda *a, **k: None) -> None:
    """Register ``fn`` as the ``backend`` implementation of ``op`` (see the module docstring)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    impls = _REGISTRY.setdefault(op, {})
    for other in impls.values():
        if other.backend != backend and other.priority == priority:
            raise ValueError(f"{op}: backends {other.backend!r} and {backend!r} share priority {priority}")
    impls[backend] = Impl(op, backend, fn, available, supports, priority, defer, describe)


def _load_backends() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for mod in _BACKEND_MODULES:
        try:
            importlib.import_module(mod)
        except Exception as exc:  # noqa: BLE001 - any import failure makes that backend unavailable
            _IMPORT_ERRORS[mod] = f"{type(exc).__name__}: {exc}"
    # Ask each backend once, outside any torch.compile trace, whether it can run in this process.
    for impls in _REGISTRY.values():
        for impl in impls.values():
            _is_available(impl)


def _is_available(impl: Impl) -> Optional[str]:
    key = (impl.op, impl.backend)
    if key not in _AVAILABLE_CACHE:
        _AVAILABLE_CACHE[key] = impl.available()
    return _AVAILABLE_CACHE[key]


def requested_backend(backend: Optional[str] = None) -> str:
    """The backend asked for: the argument if given and not None, else the environment variable (set and not
    blank; ``ANIFORMER_KERNELS_BACKEND=`` in a shell reads as unset), else auto."""
    choice = backend if backend is not None else (config.backend().strip() or "auto")
    choice = choice.strip().lower()
    if choice not in _CHOICES:
        source = "backend" if backend is not None else ENV_VAR
        raise ValueError(f"{source}={choice!r} is not one of {_CHOICES}")
    return choice


def _reasons(op: str, args: tuple) -> List[Tuple[Impl, Optional[str]]]:
    _load_backends()
    impls = sorted(_REGISTRY.get(op, {}).values(), key=lambda i: -i.priority)
    out = []
    for impl in impls:
        why = _is_available(impl)
        if why is None:
            why = impl.supports(*args)
        out.append((impl, why))
    return out


def resolve(op: str, backend: Optional[str], *args) -> Impl:
    """Pick the implementation of ``op`` for these arguments (see the module docstring for the rules)."""
    choice = requested_backend(backend)
    candidates = _reasons(op, args)
    if not candidates:
        raise KeyError(f"no implementation registered for op {op!r}")
    if choice == "auto":
        usable = [impl for impl, why in candidates if why is None]
        for impl in usable:
            if impl.defer(*args) is None:
                return impl
        if usable:
            return usable[0]
        raise BackendUnavailableError(f"{op}: no backend can run these inputs: "
                                      + "; ".join(f"{i.backend}: {w}" for i, w in candidates))
    for impl, why in candidates:
        if impl.backend == choice:
            if why is not None:
                raise BackendUnavailableError(f"{op}: backend {choice!r} was requested but cannot run: {why}")
            return impl
    err = _import_error_for(choice)
    if err:
        raise BackendUnavailableError(f"{op}: backend {choice!r} was requested but is not installed ({err})")
    raise BackendUnavailableError(f"{op}: backend {choice!r} has no implementation of this op (implemented by: "
                                  f"{', '.join(i.backend for i, _ in candidates)})")


def unsupported(op: str, backend: Optional[str], *args) -> Optional[str]:
    """Why the backend that ``backend`` asks for (as :func:`resolve` reads it: argument, environment, auto) cannot
    run ``op`` on these arguments, or ``None`` when it can. Under auto that is ``None`` whenever any backend can (the
    reference always can): the question a caller asks before taking another route than the op, instead of letting
    an explicit request fail."""
    try:
        resolve(op, backend, *args)
    except BackendUnavailableError as exc:
        return str(exc)
    return None


def _import_error_for(backend: str) -> Optional[str]:
    errs = [f"{m}: {e}" for m, e in _IMPORT_ERRORS.items() if f".{backend}." in m]
    return "; ".join(errs) if errs else None


def explain(op: str, *args) -> str:
    """A human-readable account of which backend ``auto`` picks for these arguments, and why not the others."""
    lines = []
    try:
        chosen = resolve(op, "auto", *args).backend
    except BackendUnavailableError:
        chosen = None
    for impl, why in _reasons(op, args):
        if impl.backend == chosen:
            plan = impl.describe(*args)
            lines.append(f"  {impl.backend:<10} priority {impl.priority:>3}: CHOSEN" + (f"; {plan}" if plan else ""))
        elif why is None:
            deferred = impl.defer(*args)
            lines.append(f"  {impl.backend:<10} priority {impl.priority:>3}: usable, "
                         + (f"deferred ({deferred})" if deferred else "lower priority"))
        else:
            lines.append(f"  {impl.backend:<10} priority {impl.priority:>3}: skipped ({why})")
    registered = set(_REGISTRY.get(op, {}))
    for b in BACKENDS:
        if b not in registered:
            err = _import_error_for(b)
            lines.append(f"  {b:<10} not registered" + (f" ({err})" if err else ""))
    return f"{op}: auto -> {chosen}\n" + "\n".join(lines)


def available_backends(op: Optional[str] = None) -> List[str]:
    """Backends that can run in this process (for ``op``, or for any op), best first."""
    _load_backends()
    ops = [op] if op is not None else list(_REGISTRY)
    found: Dict[str, int] = {}
    for o in ops:
        for impl in _REGISTRY.get(o, {}).values():
            if _is_available(impl) is None:
                found[impl.backend] = max(found.get(impl.backend, impl.priority), impl.priority)
    return sorted(found, key=lambda b: -found[b])
