"""The command line: `conefit render` end to end, every expected failure as one line on stderr
with nothing written, and the `fit`/`demo` plumbing around a stand-in fitter.

Most tests call `main([...])` in-process. All renders use one 48x36 camera, so the CLI's jitted
render compiles once per `capped` value for the whole module. One test runs the installed
`conefit` script in a subprocess, the only one that lets the CLI set up JAX's persistent
compilation cache (in-process, that would change the whole test process's JAX configuration).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import types

import cv2
import equinox as eqx
import jax
import numpy as np
import pytest

import conefit
from conefit import _cli
from conefit._cli import main
from conefit._cli_fitters import CLI_ADVICE
from conefit._io_camera import write_camera
from conefit._io_cone import read_cone, write_json
from conefit._io_images import read_depth
from conefit._overlay import write_overlay

from .fakes import STD, fake_result

CAMERA = conefit.Camera(40.0, 40.0, 23.5, 17.5, 48, 36)
# Fills about 390 pixels of the 48x36 image, at depths between 0.31 and 0.55 m, with the base
# disc visible (so capped and open renders differ).
CONE = {"base": [0.0, 0.15, 0.45], "axis": [0.0, -1.0, 0.5], "height": 0.32, "radius": 0.16}
# Entirely behind the camera: no pixel sees it.
HIDDEN_CONE = {"base": [0.0, 0.0, -2.0], "axis": [0.0, 0.0, 1.0], "height": 0.3, "radius": 0.1}

_enable_compilation_cache = _cli._enable_compilation_cache


@pytest.fixture(autouse=True)
def _no_compilation_cache(monkeypatch):
    # In-process runs must not point this test process's JAX at a persistent cache.
    monkeypatch.setattr(_cli, "_enable_compilation_cache", lambda: None)


@pytest.fixture
def scene(tmp_path):
    """A camera YAML and a cone JSON in `tmp_path`; returns their paths."""
    camera, cone = tmp_path / "cam.yaml", tmp_path / "cone.json"
    write_camera(camera, CAMERA)
    write_json(cone, CONE)
    return str(camera), str(cone)


@pytest.fixture(scope="module")
def truth():
    """The library's own depth (metres) and mask of CONE, capped."""
    cone = conefit.Cone(**CONE)
    # Jitted only to spare the many small compilations of an eager render.
    depth = jax.jit(conefit.render_depth)(cone, CAMERA)
    return np.asarray(depth), np.asarray(jax.jit(conefit.render_mask)(cone, CAMERA))


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _read_png(path):
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image


# ---------------------------------------------------------------------- render


def test_render_png_and_mask(capsys, scene, tmp_path, truth):
    camera, cone = scene
    depth_path, mask_path = tmp_path / "depth.png", tmp_path / "mask.png"
    code, out, err = _run(
        capsys,
        "render",
        "--camera",
        camera,
        "--cone",
        cone,
        "--depth",
        depth_path,
        "--mask",
        mask_path,
    )
    assert code == 0 and err == ""
    expected_depth, expected_mask = truth
    count = int(expected_mask.sum())
    assert out.count("\n") == 1 and "48x36" in out and f"{count} valid" in out

    stored = _read_png(depth_path)
    assert stored.dtype == np.uint16 and stored.shape == (36, 48)
    # The PNG holds round(depth * 1000): each value is within half a unit, 0.5 mm, of the
    # rendered depth (the 1e-9 covers the rounding of depth * scale itself). Misses stay 0.
    assert np.all((stored > 0) == expected_mask)
    assert np.max(np.abs(stored / 1000.0 - expected_depth)) <= 0.5 / 1000 * (1 + 1e-9)

    mask = _read_png(mask_path)
    assert mask.dtype == np.uint8 and mask.shape == (36, 48)
    np.testing.assert_array_equal(mask != 0, expected_mask)
    assert set(np.unique(mask)) == {0, 255}


def test_render_depth_scale(capsys, scene, tmp_path, truth):
    camera, cone = scene
    path = tmp_path / "depth.png"
    code, out, err = _run(
        capsys,
        "render",
        "--camera",
        camera,
        "--cone",
        cone,
        "--depth",
        path,
        "--depth-scale",
        5000,
        "--quiet",
    )
    assert code == 0 and out == "" and err == ""
    stored = _read_png(path)
    # Units of 0.2 mm: within half of one (0.1 mm) of the rendered depth.
    assert np.max(np.abs(stored / 5000.0 - truth[0])) <= 0.5 / 5000 * (1 + 1e-9)
    np.testing.assert_array_equal(read_depth(path, depth_scale=5000) > 0, truth[1])


@pytest.mark.parametrize("ext", [".tif", ".tiff", ".npy"])
def test_render_float_formats(capsys, scene, tmp_path, truth, ext):
    camera, cone = scene
    path = tmp_path / f"depth{ext}"
    code, _, err = _run(capsys, "render", "--camera", camera, "--cone", cone, "--depth", path)
    assert code == 0 and err == ""
    # float32 metres: the rendered depth rounded once to float32.
    np.testing.assert_array_equal(read_depth(path), truth[0].astype(np.float32))


def test_render_open(capsys, scene, tmp_path, truth):
    camera, cone = scene
    path = tmp_path / "depth.npy"
    code, _, _ = _run(
        capsys, "render", "--camera", camera, "--cone", cone, "--depth", path, "--open"
    )
    assert code == 0
    # CONE shows its base disc, so without it some pixels see the inside or miss.
    assert not np.array_equal(np.load(path), truth[0].astype(np.float32))
    expected = jax.jit(conefit.render_depth, static_argnames="capped")(
        conefit.Cone(**CONE), CAMERA, capped=False
    )
    np.testing.assert_array_equal(np.load(path), np.asarray(expected, dtype=np.float32))


def test_render_noise(capsys, scene, tmp_path, truth):
    camera, cone = scene
    sigma = 0.01

    def render(name, seed):
        path = tmp_path / name
        code, _, err = _run(
            capsys,
            "render",
            "--camera",
            camera,
            "--cone",
            cone,
            "--depth",
            path,
            "--noise",
            sigma,
            "--seed",
            seed,
        )
        assert code == 0 and err == ""
        return path

    a, b, c = render("a.npy", 7), render("b.npy", 7), render("c.npy", 8)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()

    depth, mask = truth
    noisy = np.load(a).astype(np.float64)
    # Only valid pixels get noise; misses stay exactly 0.
    assert np.all(noisy[~mask] == 0) and np.all(noisy[mask] > 0)
    residual = noisy[mask] - depth[mask]
    n = residual.size
    # n ~ 390 draws of N(0, sigma^2) (float32 storage adds ~3e-8 m, negligible). The sample
    # mean has standard error sigma / sqrt(n) and the sample std a relative standard error of
    # about 1 / sqrt(2 n) (3.6%); both are allowed 5 standard errors, a 1-in-a-million miss
    # for a fixed seed that never changes anyway.
    assert abs(residual.mean()) <= 5 * sigma / np.sqrt(n)
    assert abs(residual.std(ddof=1) / sigma - 1) <= 5 / np.sqrt(2 * n)


def test_render_hidden_cone_warns_and_writes(capsys, tmp_path):
    camera, cone = tmp_path / "cam.json", tmp_path / "hidden.json"
    write_camera(camera, CAMERA)
    write_json(cone, HIDDEN_CONE)
    depth, mask = tmp_path / "depth.png", tmp_path / "mask.png"
    code, out, err = _run(
        capsys, "render", "--camera", camera, "--cone", cone, "--depth", depth, "--mask", mask
    )
    assert code == 0
    assert err.startswith("conefit render: warning: ") and err.count("\n") == 1
    assert "0 valid" in out
    assert not _read_png(depth).any() and not _read_png(mask).any()


# ---------------------------------------------------------------------- render failures


def _corrupt_camera(tmp_path, camera, cone):
    open(camera, "wb").write(b"%YAML:1.0\ncamera_matrix: [1, 2\n")


def _bad_cone_key(tmp_path, camera, cone):
    content = dict(CONE)
    content["hieght"] = content.pop("height")
    open(cone, "w").write(json.dumps(content))


def _existing_outputs(tmp_path, camera, cone):
    # An older depth and mask that a failed run must leave as they were.
    (tmp_path / "out.png").write_bytes(b"old depth")
    (tmp_path / "m.png").write_bytes(b"old mask")


# (id, extra argv, setup(tmp_path, camera, cone) or None, what the message must contain)
ERROR_CASES = [
    ("missing-camera", ["--camera", "{tmp}/nope.yaml"], None, "nope.yaml: no such file"),
    ("corrupt-camera", [], _corrupt_camera, "cam.yaml: "),
    ("cone-bad-key", [], _bad_cone_key, "'hieght' (did you mean 'height'?)"),
    ("depth-scale-0", ["--depth-scale", "0"], None, "--depth-scale must be a finite number > 0"),
    ("depth-scale-negative", ["--depth-scale", "-5"], None, "--depth-scale"),
    ("depth-scale-nan", ["--depth-scale", "nan"], None, "--depth-scale"),
    ("noise-negative", ["--noise", "-1"], None, "--noise must be a finite number >= 0"),
    ("noise-inf", ["--noise", "inf"], None, "--noise"),
    ("noise-too-large", ["--noise", "100"], None, "valid depths to <= 0"),
    ("seed-negative", ["--seed", "-1"], None, "--seed must be >= 0"),
    ("depth-is-camera", ["--depth", "{tmp}/cam.yaml"], None, "refusing to overwrite an input"),
    ("mask-is-cone", ["--mask", "{tmp}/cone.json"], None, "refusing to overwrite an input"),
    ("depth-is-mask", ["--mask", "{tmp}/out.png"], None, "are the same file"),
    ("depth-dir-missing", ["--depth", "{tmp}/no/out.png"], None, "does not exist"),
    ("mask-dir-missing", ["--mask", "{tmp}/no/m.png"], None, "does not exist"),
    ("depth-is-directory", ["--depth", "{tmp}"], None, "is a directory"),
    ("png-out-of-range", ["--depth-scale", "200000"], None, "does not fit a 16-bit PNG"),
    ("depth-bad-extension", ["--depth", "{tmp}/out.jpg"], None, "unknown depth format"),
    # The depth is fine; the mask fails only when written: the depth must not appear either.
    ("mask-bad-extension", ["--mask", "{tmp}/m.jpg"], None, "m.jpg: unknown mask format"),
    (
        "old-outputs-kept",
        ["--mask", "{tmp}/m.png", "--depth-scale", "200000"],
        _existing_outputs,
        "does not fit a 16-bit PNG",
    ),
]


@pytest.mark.parametrize(
    "extra, setup, expected", [c[1:] for c in ERROR_CASES], ids=[c[0] for c in ERROR_CASES]
)
def test_render_errors(capsys, scene, tmp_path, extra, setup, expected):
    camera, cone = scene
    if setup is not None:
        setup(tmp_path, camera, cone)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    argv = ["render", "--camera", camera, "--cone", cone, "--depth", str(tmp_path / "out.png")]
    # Later options win in argparse, so `extra` overrides the defaults above.
    argv += [a.replace("{tmp}", str(tmp_path)) for a in extra]

    code, out, err = _run(capsys, *argv)
    assert code == 2
    assert out == ""
    assert err.startswith("conefit render: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert expected in err, err
    # Nothing created (no output, no temporary), nothing changed.
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == []


def test_usage_errors_are_one_line(capsys, scene, tmp_path):
    """argparse's usage errors (a missing option or value, an unknown option, no command) are
    one line on stderr like every expected failure, pointing at --help, exit code 2."""
    camera, cone = scene
    cases = [
        (
            ["render", "--camera", camera, "--cone", cone],
            "conefit render: error: the following arguments are required: --depth",
        ),
        (
            [
                "render",
                "--camera",
                camera,
                "--cone",
                cone,
                "--depth",
                tmp_path / "x.png",
                "--bogus",
            ],
            "conefit: error: unrecognized arguments: --bogus",
        ),
        (
            [
                "render",
                "--camera",
                camera,
                "--cone",
                cone,
                "--depth",
                tmp_path / "x.png",
                "--noise",
            ],
            "conefit render: error: argument --noise: expected one argument",
        ),
        ([], "conefit: error: the following arguments are required: COMMAND"),
    ]
    for argv, expected in cases:
        code, out, err = _run(capsys, *argv)
        prog = expected.split(": error")[0]
        assert (code, out) == (2, "")
        assert err == f"{expected} (see {prog} --help)\n", err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam.yaml", "cone.json"]


def test_help_and_version(capsys):
    code, out, _ = _run(capsys, "--version")
    assert code == 0 and out.strip() == f"conefit {conefit.__version__}"
    code, out, _ = _run(capsys, "--help")
    assert code == 0
    assert all(name in out for name in ("render", "fit", "demo", "exit codes"))
    code, out, _ = _run(capsys, "render", "--help")
    assert code == 0
    for option in (
        "--camera",
        "--cone",
        "--depth",
        "--mask",
        "--depth-scale",
        "--noise",
        "--seed",
        "--open",
        "--quiet",
    ):
        assert option in out
    flat = " ".join(out.split())
    assert "metres" in flat and "units per metre" in flat and "pixels" in flat
    code, out, _ = _run(capsys, "fit", "--help")
    assert code == 0
    for option in (
        "--camera",
        "--depth-scale",
        "--fix",
        "--init",
        "--robust",
        "--open",
        "--json",
        "--overlay",
        "--verbose",
        "--quiet",
        "--mask",
        "--json-dir",
        "--overlay-dir",
        "--csv",
        "--batch-size",
    ):
        assert option in out


# ---------------------------------------------------------------------- compilation cache


def test_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert _cli._cache_dir() == os.path.join(str(tmp_path), "conefit")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    for unusable in ("", "relative/dir"):
        monkeypatch.setenv("XDG_CACHE_HOME", unusable)
        assert _cli._cache_dir() == os.path.join(str(tmp_path / "home"), ".cache", "conefit")
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert _cli._cache_dir() == os.path.join(str(tmp_path / "home"), ".cache", "conefit")


def test_cache_dir_that_cannot_be_created_is_skipped(monkeypatch, tmp_path):
    # An earlier in-process CLI test may have set this process's cache directory already (and
    # _enable_compilation_cache keeps a directory that is set): clear it for the test and put
    # it back after, so the test runs whatever ran before it.
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        blocker = tmp_path / "a-file"
        blocker.write_text("not a directory")
        monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
        assert _enable_compilation_cache() is None
        assert not jax.config.jax_compilation_cache_dir
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_installed_script(tmp_path, truth):
    """The `conefit` console script and `python -m conefit`, in fresh processes."""
    script = os.path.join(os.path.dirname(sys.executable), "conefit")
    assert os.path.exists(script), f"{script} missing: pip install -e . to install the entry point"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    run = lambda *argv: subprocess.run(argv, capture_output=True, text=True, env=env, timeout=300)

    result = run(script, "--help")
    assert result.returncode == 0 and "render" in result.stdout and result.stderr == ""
    result = run(sys.executable, "-m", "conefit", "--version")
    assert result.returncode == 0 and result.stdout.strip() == f"conefit {conefit.__version__}"

    camera, cone = tmp_path / "cam.yaml", tmp_path / "cone.json"
    write_camera(camera, CAMERA)
    write_json(cone, CONE)
    depth = tmp_path / "depth.png"
    result = run(
        script, "render", "--camera", str(camera), "--cone", str(cone), "--depth", str(depth)
    )
    assert result.returncode == 0, result.stderr
    assert "48x36" in result.stdout
    stored = _read_png(depth)
    expected = truth[0]
    # That process renders in float32 (no x64): half a millimetre of quantisation plus float32
    # rounding of depths below 1 m (~1e-7 m) and of the ray algebra, well under 0.1 mm.
    assert np.max(np.abs(stored / 1000.0 - expected)) <= 0.5e-3 + 1e-4
    # The CLI process filled the persistent compilation cache.
    assert os.listdir(tmp_path / "xdg" / "conefit")

    result = run(
        script, "render", "--camera", str(camera), "--cone", str(cone), "--depth", str(camera)
    )
    assert result.returncode == 2
    assert result.stderr.startswith("conefit render: error: ") and result.stderr.count("\n") == 1


# ---------------------------------------------------------------------- fit and demo
# Most of these exercise the CLI around a stand-in `conefit._fit` (what the CLI passes and
# writes); one runs the real fitter end to end. Tests of the fitter's accuracy belong with it.


def test_fit_real(capsys, scene, tmp_path, truth):
    """`conefit fit` with the real fit_depth, from the true cone with the radius fixed: the
    fit stays at the truth (a noiseless render), and --json and --overlay are written."""
    camera, cone = scene
    depth = tmp_path / "depth.npy"
    assert main(["render", "--camera", camera, "--cone", cone, "--depth", str(depth)]) == 0
    out_json, overlay = tmp_path / "fit.json", tmp_path / "overlay.png"
    code, out, err = _run(
        capsys,
        "fit",
        depth,
        "--camera",
        camera,
        "--init",
        cone,
        "--fix",
        "radius",
        "--json",
        out_json,
        "--overlay",
        overlay,
    )
    assert code == 0, err
    assert "converged: yes" in out
    record = json.loads(out_json.read_text())
    assert record["converged"] is True
    # Fixed: the init's radius, rounded to the float32 of the depth image's dtype at most.
    assert record["radius"] == pytest.approx(CONE["radius"], rel=1e-7)
    assert record["std"]["radius"] == 0
    # From the exact answer on exact (float32-stored) data, the fit moves by rounding only;
    # 1e-5 m is float32 rounding of sub-metre depths with a wide margin.
    fitted = read_cone(out_json)
    np.testing.assert_allclose(np.asarray(fitted.base), CONE["base"], atol=1e-5)
    np.testing.assert_allclose(record["height"], CONE["height"], atol=1e-5)
    assert _read_png(overlay).shape == (36, 48, 3)


class _FakeFit:
    """A stand-in `fit_depth` that records its call and answers with a fixed FitResult."""

    def __init__(self, converged=True):
        self.calls = []
        self.converged = converged

    def __call__(self, depth, camera, **kwargs):
        self.calls.append((depth, camera, kwargs))
        return fake_result(
            conefit.Cone(**CONE), STD, converged=self.converged, steps=12, rms=0.0021,
            unidentified=("radius",),
        )  # fmt: skip


@pytest.fixture
def fake_fit(monkeypatch):
    fake = _FakeFit()
    monkeypatch.setitem(sys.modules, "conefit._fit", types.SimpleNamespace(fit_depth=fake))
    return fake


@pytest.fixture
def depth_png(capsys, scene, tmp_path):
    path = tmp_path / "depth.png"
    assert main(["render", "--camera", scene[0], "--cone", scene[1], "--depth", str(path)]) == 0
    capsys.readouterr()
    return str(path)


@pytest.mark.parametrize("command", ["fit", "demo"])
def test_fit_not_available(capsys, monkeypatch, scene, depth_png, tmp_path, command):
    # A None entry makes `from ._fit import fit_depth` fail as if the module did not exist.
    monkeypatch.setitem(sys.modules, "conefit._fit", None)
    argv = (
        [depth_png, "--camera", scene[0]]
        if command == "fit"
        else ["--overlay", tmp_path / "demo.png"]
    )
    code, out, err = _run(capsys, command, *argv)
    assert code == 2 and out == ""
    assert err == f"conefit {command}: not available in this build\n"
    assert not (tmp_path / "demo.png").exists()


@pytest.mark.parametrize(
    "extra, expected",
    [
        (["--fix", "base,hieght"], "unknown field 'hieght'"),
        (["--fix", "axis"], "--fix needs --init"),
        (["--depth-scale", "0"], "--depth-scale"),
        (["--noise", "0"], "--noise must be a finite number > 0, got 0"),
        (["--noise", "-0.001"], "--noise must be a finite number > 0, got -0.001"),
        (["--noise", "nan"], "--noise must be a finite number > 0, got nan"),
        (["--noise", "1mm"], "argument --noise: invalid float value: '1mm'"),
        (["--json", "{depth}"], "refusing to overwrite an input"),
        (["--max-pixels", "1999"], "--max-pixels must be an integer >= 2000"),
        (["--max-pixels", "2e3"], "argument --max-pixels: invalid int value: '2e3'"),
    ],
)
def test_fit_option_errors(capsys, fake_fit, scene, depth_png, extra, expected):
    argv = ["fit", depth_png, "--camera", scene[0]] + [a.format(depth=depth_png) for a in extra]
    code, out, err = _run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.startswith("conefit fit: error: ") and err.count("\n") == 1 and expected in err
    assert fake_fit.calls == []


def test_fitter_advice_in_cli_options():
    """Every piece of advice the fitters give (`conefit._result.ADVICE`) has the command line's
    words, and a result's message and an error's text put them in place of the library's."""
    from conefit._result import ADVICE, AdvisedError

    assert set(CLI_ADVICE) <= set(ADVICE)
    assert set(ADVICE) - set(CLI_ADVICE) == {"fix_scale"}  # the same words in both
    for key, option in CLI_ADVICE.items():
        err = AdvisedError("`depth`: no start; {advice}.", key)
        assert str(err) == f"`depth`: no start; {ADVICE[key]}."
        assert err.describe(CLI_ADVICE) == f"`depth`: no start; {option}."
    misfit = fake_result(conefit.Cone(**CONE), STD, converged=False)
    misfit = eqx.tree_at(lambda r: r.result, misfit, conefit.RESULTS.misfit)
    words = misfit.describe(CLI_ADVICE)
    assert "outliers (try --robust huber)" in words and "pass --noise SIGMA" in words, words
    assert "robust='huber'" in misfit.message and "pass `noise`" in misfit.message


def test_fit_background_value_is_one_line(capsys, scene, tmp_path, truth):
    """A 16-bit depth PNG whose background is 65535 (a no-data value), fitted with the real
    fit_depth: one line naming the value, exit 2, no output written."""
    depth, _ = truth
    png = tmp_path / "bg.png"
    assert cv2.imwrite(
        str(png), np.where(depth > 0, np.round(depth * 1000), 65535).astype(np.uint16)
    )
    out_json = tmp_path / "fit.json"
    code, out, err = _run(capsys, "fit", png, "--camera", scene[0], "--json", out_json)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert err.startswith("conefit fit: error: ") and "at the same depth 65.535 m" in err
    assert not out_json.exists()


@pytest.mark.parametrize("converged", [True, False])
def test_fit_outputs(capsys, monkeypatch, scene, depth_png, tmp_path, converged):
    fake = _FakeFit(converged)
    monkeypatch.setitem(sys.modules, "conefit._fit", types.SimpleNamespace(fit_depth=fake))
    out_json, overlay = tmp_path / "fit.json", tmp_path / "overlay.png"
    code, out, err = _run(
        capsys,
        "fit",
        depth_png,
        "--camera",
        scene[0],
        "--init",
        scene[1],
        "--fix",
        "axis,height",
        "--robust",
        "huber",
        "--open",
        "--noise",
        "0.002",
        "--max-pixels",
        "5000",
        "--json",
        out_json,
        "--overlay",
        overlay,
    )
    assert code == (0 if converged else 1)
    assert ("did not converge" in err) == (not converged)
    assert "rms 2.100 mm" in out and "apex" in out

    ((depth, camera, kwargs),) = fake.calls
    assert depth.shape == (36, 48) and camera.width == 48
    assert kwargs["fixed"] == ("axis", "height") and kwargs["capped"] is False
    assert kwargs["robust"] == "huber" and kwargs["verbose"] is False and kwargs["noise"] == 0.002
    assert kwargs["max_pixels"] == 5000
    assert isinstance(kwargs["init"], conefit.Cone)

    record = json.loads(out_json.read_text())
    assert set(record) == {
        "base",
        "axis",
        "height",
        "radius",
        "apex",
        "std",
        "converged",
        "message",
        "steps",
        "rms",
        "unidentified",
    }
    assert record["converged"] is converged and record["unidentified"] == ["radius"]
    assert record["std"]["radius"] == float("inf") and record["steps"] == 12
    read_cone(out_json)  # a fit's JSON is a valid --init
    image = _read_png(overlay)
    assert image.shape == (36, 48, 3) and image.dtype == np.uint8


def test_overlay(tmp_path, truth):
    depth, mask = truth
    path = tmp_path / "overlay.png"
    write_overlay(path, depth, CAMERA, conefit.Cone(**CONE))
    image = _read_png(path)
    assert image.shape == (36, 48, 3)
    white = np.all(image == 255, axis=-1)
    # The outline runs along the silhouette and the axis inside it (the segment from base
    # centre to apex lies in the cone); only the apex's 2-pixel circle may reach beyond it.
    near = cv2.dilate(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert white[mask].any() and not white[~near].any()
    # Invalid pixels away from the drawing are black; valid ones are colour-mapped.
    assert np.all(image[0, 0] == 0)
    inside = mask & ~white
    assert np.all(image[inside].max(axis=-1) > 0)


def test_demo(capsys, fake_fit, tmp_path):
    overlay = tmp_path / "demo.png"
    code, out, err = _run(capsys, "demo", "--overlay", overlay, "--noise", 0.001)
    assert code == 0 and err == ""
    assert "truth" in out and "160x120" in out
    # The truth and fit columns stay apart: the base line shows two vectors, not "][".
    base_line = next(line for line in out.splitlines() if line.startswith("base "))
    assert base_line.count("[") >= 2 and "][" not in base_line, base_line
    ((depth, camera, kwargs),) = fake_fit.calls
    assert kwargs == {} and depth.shape == (120, 160) and (depth > 0).sum() > 1000
    assert _read_png(overlay).shape == (120, 160, 3)
