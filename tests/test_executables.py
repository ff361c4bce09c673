"""`_executables.KeptOnDisk`: the fit's Jacobian program written beside JAX's compilation cache
and loaded by a later process without tracing, bit for bit the same program; a file that does
not load is a miss, not an error, and nothing that does not run is written; another release's
executable is written whole beside JAX's cache of this one's; the key tells apart what the
program was compiled for; the smaller programs kept the same way (a closure by its name, an
output structure given by a function) load as they were written.

One subprocess, so that this test process's JAX never points at a persistent cache.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from conefit import _executables

_SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, logging, os, re, sys, types
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    import numpy as np
    import conefit
    from conefit import _depth_data, _executables, _options, _programs
    from conefit._solve import linearise_normal

    camera = conefit.Camera.look_at(
        (1.0, 0.3, 0.8), (0.0, 0.0, 0.15), (0.0, 0.0, 1.0), 150.0, 150.0, 48.0, 36.0, 96, 72
    )
    cone = conefit.Cone(np.zeros(3), np.array([0.1, 0.0, 1.0]), 0.4, 0.15)
    depth = np.asarray(jax.jit(conefit.render_depth)(cone, camera), np.float32)

    # What is traced from here to the first linearisation: host arrays reach JAX without a
    # program of their own (`jnp.asarray` of a numpy array traces `stage`, once per shape).
    traced = []
    class Traced(logging.Handler):
        def emit(self, record):
            found = re.match(r"Finished tracing \\+? ?(?:transforming )?(\\S+) for",
                             record.getMessage())
            traced.extend(found.groups() if found else ())
    logging.getLogger("jax").addHandler(Traced())
    logging.getLogger("jax").setLevel(logging.DEBUG)
    jax.config.update("jax_log_compiles", True)
    conefit.Camera(150.0, 150.0, 48.0, 36.0, 96, 72, R=np.eye(3), t=[0.0, 0.0, 0.5])
    conefit.Cone([0.0, 0.0, 0.0], np.array([0.0, 0.0, 1.0], np.float32), 0.4, 0.15)
    built = list(traced)
    options = _options.FitOptions.resolve(dtype=np.float32)
    problem = _depth_data.DepthProblem.build(
        depth, camera, options, sigma=1.0, silhouette_weight=5e-5, robust=None, noise=None
    )
    model = problem.model(cone, options.free)
    theta = _programs.initial_at(model, options.param_dtype)
    args = (model, problem.data, theta)
    out_tree = jax.tree.structure((0, 0, 0, 0))
    folder = os.path.join(sys.argv[1], _executables.SUBDIRECTORY)

    # (Building the problem wrote `pixel_rays_at`'s executable, one of the smaller programs.)
    earlier = set(os.listdir(folder))
    writer = _executables.KeptOnDisk(linearise_normal, out_tree)
    first = [np.asarray(a) for a in writer(*args)]
    jax.config.update("jax_log_compiles", False)
    files = sorted(set(os.listdir(folder)) - earlier)

    # A later process's instance: loads, and never lowers (traces) the program, neither by
    # its `jax.jit` nor by the versioned one it compiles what it writes with.
    reader = _executables.KeptOnDisk(linearise_normal, out_tree)
    def refuse(*a, **k):
        raise AssertionError("traced")
    def no_tracing(program):
        program._jit = program._versioned = types.SimpleNamespace(lower=refuse)
    no_tracing(reader)
    again = [np.asarray(a) for a in reader(*args)]
    same = all(np.array_equal(a, b) for a, b in zip(first, again))

    # A file cut short does not load: a miss, compiled again. That compile comes from JAX's
    # cache, whose executables XLA CPU does not serialise whole: the file is then left empty
    # (marked), or, should it serialise, written whole; either way what is there runs.
    path = os.path.join(folder, files[0])
    with open(path, "r+b") as f:
        f.truncate(1000)
    with open(path, "rb") as f:
        broken = _executables.KeptOnDisk(linearise_normal, out_tree)._deserialize(f.read(), args)
    recompiled = [np.asarray(a) for a in _executables.KeptOnDisk(linearise_normal, out_tree)(*args)]
    size = os.path.getsize(path)
    marked = size == 0
    with open(path, "rb") as f:
        whole = _executables.KeptOnDisk(linearise_normal, out_tree)._deserialize(f.read(), args)
    replaced = marked or whole is not None
    later = [np.asarray(a) for a in _executables.KeptOnDisk(linearise_normal, out_tree)(*args)]
    rerun = all(np.array_equal(a, b) for a, b in zip(first, recompiled + later))

    # What the program was compiled for is in the key: a static field, a dtype, a size.
    key = _executables.executable_key("f", args)
    open_data = dataclasses.replace(problem.data, capped=False)
    other_keys = [
        _executables.executable_key("f", (model, open_data, theta)),
        _executables.executable_key("f", (model, problem.data, theta.astype(np.float32))),
        _executables.executable_key("f", (model, _depth_data.make_depth_data(
            problem.obs, camera, np.float32, None, True, 5e-5, 1.0, stride=4), theta)),
        _executables.executable_key("g", args),
    ]
    # Another release of conefit (another source digest) with JAX's cache kept: its
    # executable is compiled afresh under its own name, and written whole; the same outputs
    # as the first, so the name changes no arithmetic.
    _executables.source_fingerprint = lambda: "0" * 64
    upgraded = _executables.KeptOnDisk(linearise_normal, out_tree)
    after = [np.asarray(a) for a in upgraded(*args)]
    new = [n for n in os.listdir(folder) if n not in files and n not in earlier]
    with open(os.path.join(folder, new[0]), "rb") as f:
        upgraded_whole = len(new) == 1 and upgraded._deserialize(f.read(), args) is not None
    upgraded_same = all(np.array_equal(a, b) for a, b in zip(first, after))

    # The smaller programs kept the same way: named closures (`render_mask` for each
    # `capped`) and an output structure given by a function (`cone_jacobian`'s two Cones).
    small = lambda: (
        _programs._render_mask_program(True), _programs._render_mask_program(False),
        _executables.KeptOnDisk(
            _programs._cone_jacobian, _programs._two_cones, name="cone_jacobian"
        ),
    )
    small_args = [(cone, camera), (cone, camera), (model, theta)]
    before = set(os.listdir(folder))
    written = [jax.tree.leaves(p(*a)) for p, a in zip(small(), small_args)]
    small_files = len(set(os.listdir(folder)) - before)
    loaded = []
    for p, a in zip(small(), small_args):
        no_tracing(p)
        loaded.append(jax.tree.leaves(p(*a)))
    small_same = all(
        np.array_equal(x, y) for w, l in zip(written, loaded) for x, y in zip(w, l)
    )

    print(json.dumps(dict(
        small_files=small_files, small_same=small_same, built=built, traced=traced,
        upgraded_whole=upgraded_whole, upgraded_same=upgraded_same,
        files=len(files), same=same, broken=broken is None, rerun=rerun,
        marked=marked, replaced=replaced,
        distinct=len(set(other_keys + [key])) == 5,
    )))
    """
)


@pytest.fixture(scope="module")
def script_out(tmp_path_factory):
    """The script's findings, from one subprocess (its compiles are the tests' cost)."""
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(tmp_path_factory.mktemp("cache"))],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_executable_is_loaded_without_tracing_and_misses_on_a_bad_file(script_out):
    out = script_out
    assert out["files"] == 1, out
    assert out["same"], out
    assert out["broken"] and out["distinct"], out
    assert out["rerun"] and out["replaced"], out
    assert out["upgraded_whole"] and out["upgraded_same"], out
    assert out["small_files"] == 3 and out["small_same"], out
    print("the recompiled executable", "marked" if out["marked"] else "written whole")


def test_host_arrays_reach_jax_without_programs_of_their_own(script_out):
    # Building a Camera and a Cone from concrete values traces nothing; building the fit's
    # problem and its first linearisation traces no `stage` (jnp.asarray of a host array).
    assert script_out["built"] == [], script_out["built"]
    traced = script_out["traced"]
    assert "stage" not in traced and "linearise_normal" in traced, traced


def test_fingerprint_follows_the_python_sources(tmp_path):
    """The key's source digest changes with a byte of any module or a module's name, and not
    with files that are not Python source."""
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "b.py").write_text("y = 2\n")
    first = _executables.fingerprint(str(tmp_path))
    (tmp_path / "notes.txt").write_text("not code")
    assert _executables.fingerprint(str(tmp_path)) == first
    (tmp_path / "b.py").write_text("y = 3\n")
    edited = _executables.fingerprint(str(tmp_path))
    assert edited != first
    (tmp_path / "b.py").rename(tmp_path / "c.py")
    assert _executables.fingerprint(str(tmp_path)) not in (first, edited)
    assert len(_executables.source_fingerprint()) == 64
