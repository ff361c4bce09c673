"""A compiled program kept on disk between processes, traced once for all of them
(`KeptOnDisk`).

JAX's persistent compilation cache (the `conefit` command turns it on) saves compiling, but a
process that finds a program there still traces and lowers it to look it up. For the fit's
Jacobian program, `linearise_normal`, whose custom derivative's conditionals are traced under
`jvp` and `vmap`, that is about 0.95 s at each of a fit's two problem sizes: half of what a
second `conefit fit` spent before fitting (benchmarks/RESULTS.md, bench_compile); the silhouette
check's render takes 0.25 s, the smaller programs 20-100 ms each (`_programs` says which are
kept). Where that cache is on, the executable itself is written beside it, keyed by what it
was compiled for (the arguments' structure with their static fields, their abstract values,
the JAX version, the backend and conefit's own source), and a later process loads it without
tracing. Without the cache nothing is written and the program is an ordinary `jax.jit`.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile

import jax
import jaxlib
import numpy as np
from jax.experimental import serialize_executable
from jax.tree_util import PyTreeDef

# The executables' folder inside JAX's compilation cache directory.
SUBDIRECTORY = "conefit-executables"


def fingerprint(folder: str) -> str:
    """A digest of the names and contents of the Python files in `folder`."""
    digest = hashlib.sha256()
    for name in sorted(os.listdir(folder)):
        if name.endswith(".py"):
            with open(os.path.join(folder, name), "rb") as f:
                digest.update(name.encode() + b"\0" + f.read() + b"\0")
    return digest.hexdigest()


@functools.cache
def source_fingerprint() -> str:
    """`fingerprint` of conefit's own source: an executable compiled from other code (another
    release, an edited checkout) is never loaded."""
    return fingerprint(os.path.dirname(os.path.abspath(__file__)))


def executable_key(name: str, args) -> str:
    """The file name an executable of `name` compiled for `args` is kept under."""
    leaves, treedef = jax.tree.flatten(args)
    parts = [
        name,
        str(treedef),  # with the static fields' values (a DepthData's `capped`, a Camera's size)
        *(str(jax.typeof(x)) for x in leaves),  # shape, dtype, weak type
        jax.__version__,
        jaxlib.__version__,
        jax.default_backend(),
        jax.devices()[0].device_kind,
        source_fingerprint(),
    ]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _same(a, b) -> bool:
    """Whether two outputs are the same arrays bit for bit."""
    return all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


class KeptOnDisk:
    """`jax.jit(fun)`, whose executables are also kept in JAX's compilation cache directory
    (when one is set, `jax_compilation_cache_dir`) and loaded from there by later processes.
    Positional arguments only; `out_tree` is the structure of `fun`'s outputs, or a function
    of the call's arguments that returns it (stored with nothing else, so that loading unpickles
    nothing); `name` names the program in its key and in JAX's cache (`fun.__name__` by
    default: give one where `fun` is a closure, say over a static argument). Calls under a
    trace (inside a user's `jit` or `vmap`) go to the `jax.jit`.

    Nothing is written that does not load and give the same outputs: XLA CPU serialises an
    executable that JAX loaded from its own cache without its kernels, and one loaded from
    such a file fails to run ("Function ... not found"). So a new executable is loaded back
    and run once on the call's arguments before it is written (where it fails, an empty file
    marks the key, and later processes take the `jax.jit`: this folder deleted and JAX's cache
    kept), and a loaded one's first run is checked the same way."""

    def __init__(self, fun, out_tree, name: str | None = None):
        self._jit = jax.jit(fun)
        self._name = f"{fun.__module__}.{name or fun.__qualname__}"
        self._out_tree = out_tree
        self._loaded = {}  # (treedef, abstract values) -> executable, or the jax.jit

        # What is written is compiled under a name that carries the source's digest: JAX's
        # cache, keyed by the program's text, then holds no copy of it from another release
        # of conefit, whose executable would not serialise whole (above).
        def versioned(*args):
            return fun(*args)

        versioned.__name__ = f"{name or fun.__name__}_{source_fingerprint()[:16]}"
        versioned.__qualname__ = versioned.__name__
        self._versioned = jax.jit(versioned)

    def __call__(self, *args):
        directory = jax.config.jax_compilation_cache_dir
        leaves, treedef = jax.tree.flatten(args)
        if not directory or any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self._jit(*args)
        seen = (treedef, tuple(jax.typeof(x) for x in leaves))
        run = self._loaded.get(seen)
        if run is not None:
            return run(*args)
        path = os.path.join(directory, SUBDIRECTORY, executable_key(self._name, args))
        out, run = self._first_call(path, args)
        self._loaded[seen] = run
        return out

    def _first_call(self, path, args):
        """(outputs, what later calls run) for the first call at these arguments: the
        executable at `path` where it loads and runs; the `jax.jit` where `path` is a mark;
        else the `jax.jit`'s executable, written to `path` where it loads back and gives the
        same outputs (else the mark)."""
        try:
            with open(path, "rb") as f:
                payload = f.read()
        except OSError:
            payload = None
        if payload == b"":  # marked: this key's executable does not serialise
            return self._jit(*args), self._jit
        loaded = None if payload is None else self._deserialize(payload, args)
        if loaded is not None:
            try:
                return jax.block_until_ready(loaded(*args)), loaded
            except Exception:  # a file that does not run is a miss, and is replaced
                pass
        compiled = self._versioned.lower(*args).compile()
        out = compiled(*args)
        payload, _, _ = serialize_executable.serialize(compiled)
        back = self._deserialize(payload, args)
        try:
            good = back is not None and _same(back(*args), out)
        except Exception:
            good = False
        self._write(path, payload if good else b"")
        return out, compiled

    def _deserialize(self, payload, args):
        """`payload` loaded as an executable for `args`, or None where it does not load."""
        try:
            in_tree = jax.tree.structure((args, {}))
            out_tree = self._out_tree
            if not isinstance(out_tree, PyTreeDef):
                out_tree = out_tree(*args)
            return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
        except Exception:  # any failure to load is a cache miss, never the caller's error
            return None

    @staticmethod
    def _write(path, payload: bytes) -> None:
        """`payload` to `path`, atomically (a reader sees the whole file or none); a folder
        that cannot be written is left without it."""
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(payload)
                os.replace(tmp, path)
            except BaseException:
                os.unlink(tmp)
                raise
        except OSError:
            pass
