"""`conefit fit` with many depth images (one fit each, JSON per image, CSV summary, progress
bar, carrying on past failures) and with mask views (one fit of every view with fit_masks).

Most tests run the CLI in-process around stand-in fitters: they check what the CLI reads,
passes, pairs and writes, not the fits. One test runs the real `fit_depth` over several images
(on CONE's 48x36 image, the programs test_cli.py's real fit compiles); one runs the real
`fit_masks` over three views, where this build has it. The stand-in images are constant depths
written with NumPy: no JAX at all.
"""

from __future__ import annotations

import csv
import io
import json
import pathlib
import shutil
import sys
import types

import equinox as eqx
import jax
import numpy as np
import pytest

import conefit
from conefit import _cli
from conefit._io import InputError
from conefit._io_camera import write_camera
from conefit._io_cone import read_cone, write_json
from conefit._io_images import read_depth, write_depth, write_mask
from conefit._progress import Progress, duration
from tests.fakes import MAX_STEPS_MESSAGE, fake_result, stacked
from tests.test_cli import CAMERA, CONE, _read_png, _run

# A second calibration of another size: a view paired with the wrong camera fails on size.
CAMERA_B = conefit.Camera(32.0, 32.0, 19.5, 14.5, 40, 30)
FIELDS = ("base", "axis", "height", "radius")


@pytest.fixture(autouse=True)
def _no_compilation_cache(monkeypatch):
    # In-process runs must not point this test process's JAX at a persistent cache.
    monkeypatch.setattr(_cli, "_enable_compilation_cache", lambda: None)


def _tree(tmp_path):
    """{relative path: bytes} of every file under tmp_path."""
    return {
        str(p.relative_to(tmp_path)): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()
    }


def _depth_file(path, camera, value):
    """A constant depth image of `value` metres, the size of `camera`."""
    np.save(path, np.full((camera.height, camera.width), value, np.float32))
    return str(path)


def _cameras(tmp_path):
    a, b = tmp_path / "cam.yaml", tmp_path / "cam_b.json"
    write_camera(a, CAMERA)
    write_camera(b, CAMERA_B)
    return str(a), str(b)


def _fake_result(height, converged=True):
    cone = conefit.Cone(base=CONE["base"], axis=CONE["axis"], height=height, radius=CONE["radius"])
    std = {"base": [1e-3, 2e-3, 3e-3], "axis": [4e-3, 5e-3, 6e-3], "height": 7e-3, "radius": np.inf}
    return fake_result(cone, std, converged=converged)


class _FakeFitDepth:
    """Answers by the image's constant depth d: height d / 2; d = 0.53 is refused (ValueError)
    and d = 0.54 does not converge."""

    def __init__(self):
        self.calls = []

    def __call__(self, depth, camera, **kwargs):
        self.calls.append((np.asarray(depth), camera, kwargs))
        value = round(float(np.max(depth)), 4)
        if value == 0.53:
            raise ValueError("`depth` has 3 valid pixels; at least 20 are needed")
        return _fake_result(value / 2, converged=value != 0.54)


@pytest.fixture
def fake_depth(monkeypatch):
    """A stand-in fit_depth, and no batch fitter (a None entry makes `from ._batch import ...`
    fail as if the module did not exist): images are fitted one by one."""
    fake = _FakeFitDepth()
    monkeypatch.setitem(sys.modules, "conefit._fit", types.SimpleNamespace(fit_depth=fake))
    monkeypatch.setitem(sys.modules, "conefit._batch", None)
    return fake


class _FakeFitDepthBatch:
    """A stand-in fit_depth_batch answering each image as _FakeFitDepth does, in the batch
    FitResult's shape: Cone and std fields with a leading batch axis, tuples for the rest.
    A batch holding a 0.53 image is refused, as the real one refuses one of too few pixels."""

    def __init__(self):
        self.calls = []

    def __call__(self, depths, cameras, **kwargs):
        self.calls.append((np.asarray(depths), cameras, kwargs))
        values = [round(float(np.max(d)), 4) for d in depths]
        if 0.53 in values:
            raise ValueError(f"`depths[{values.index(0.53)}]` has 3 valid pixels; at least 20")
        results = [_fake_result(v / 2, converged=v != 0.54) for v in values]
        results = [eqx.tree_at(lambda r: r.steps, r, r.steps + i) for i, r in enumerate(results)]
        return stacked(results)


@pytest.fixture
def fake_batch(monkeypatch, fake_depth):
    fake = _FakeFitDepthBatch()
    monkeypatch.setitem(sys.modules, "conefit._batch", types.SimpleNamespace(fit_depth_batch=fake))
    return fake


# ---------------------------------------------------------------------- argument order


@pytest.mark.parametrize(
    "argv, views, cameras",
    [
        ("D1 --camera C1 --mask M2 --camera C2", "d:D1 m:M2", "C1 C2"),
        ("--mask M2 --camera C2 D1 --camera C1", "m:M2 d:D1", "C2 C1"),
        # Positionals after options, abbreviations and --opt=value forms.
        (
            "D1 D2 --camera C1 D3 --cam=C2 --mas M4 --camera C3 --camera C4",
            "d:D1 d:D2 d:D3 m:M4",
            "C1 C2 C3 C4",
        ),
        # An option's value that looks like a negative number, store_true options between images.
        ("D1 --depth-scale -5 D2 --camera C --open D3 --quiet", "d:D1 d:D2 d:D3", "C"),
        # After `--` everything is an image, also what starts with `-`.
        ("D1 --camera C -- -weird.png D4", "d:D1 d:-weird.png d:D4", "C"),
        ("D1 --camera C --mask=M=1 -5", "d:D1 m:M=1 d:-5", "C"),
    ],
)
def test_views_in_order(argv, views, cameras):
    parser, fit = _cli._parser()
    args = _cli._parse_args(parser, fit, ["fit", *argv.split()])
    expected = [({"d": "depth", "m": "mask"}[v[0]], v[2:]) for v in views.split()]
    assert args.views == expected
    assert args.camera == cameras.split()


@pytest.mark.parametrize(
    "argv, expected",
    [
        ("D1 --camera C --bogus", "unrecognized arguments: --bogus"),
        ("D1 --camera C --js x", "ambiguous option: --js could match --json, --json-dir"),
        ("D1", "the following arguments are required: --camera"),
    ],
)
def test_fit_usage_errors(capsys, argv, expected):
    code, out, err = _run(capsys, "fit", *argv.split())
    assert (code, out) == (2, "")
    assert err == f"conefit fit: error: {expected} (see conefit fit --help)\n", err


def test_fit_nothing_to_fit(capsys, tmp_path):
    camera, _ = _cameras(tmp_path)
    code, out, err = _run(capsys, "fit", "--camera", camera)
    assert code == 2 and out == ""
    assert err.startswith("conefit fit: error: nothing to fit") and err.count("\n") == 1


# ---------------------------------------------------------------------- many depth images


def test_many_images(capsys, fake_depth, tmp_path):
    """Five images, one camera: two fit, one is refused by the fitter, one does not converge,
    one is a corrupt file; each gets its row, the good ones their JSON and overlay."""
    camera, _ = _cameras(tmp_path)
    scans = tmp_path / "scans"
    scans.mkdir()
    names = ["a.npy", "b.npy", "c.npy", "d.npy", "e.png"]
    for name, value in zip(names[:4], (0.50, 0.52, 0.53, 0.54)):
        _depth_file(scans / name, CAMERA, value)
    (scans / "e.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    paths = [str(scans / name) for name in names]
    out_csv, json_dir, overlay_dir = tmp_path / "fits.csv", tmp_path / "j", tmp_path / "o"
    inputs = _tree(tmp_path)
    with pytest.raises(InputError) as corrupt:  # the reader's own words for this file
        read_depth(paths[4])
    assert corrupt.value.path == paths[4]

    code, out, err = _run(
        capsys,
        "fit",
        *paths,
        "--camera",
        camera,
        "--json-dir",
        json_dir,
        "--overlay-dir",
        overlay_dir,
        "--csv",
        out_csv,
        "--robust",
        "huber",
    )
    assert code == 1
    assert "Traceback" not in err and "\r" not in err  # stderr is no terminal: no bar
    assert err.splitlines() == [
        f"conefit fit: {paths[2]}: `depth` has 3 valid pixels; at least 20 are needed",
        f"conefit fit: {paths[3]}: did not converge: {MAX_STEPS_MESSAGE}",
        f"conefit fit: {paths[4]}: {corrupt.value.reason}",
    ]
    lines = out.splitlines()
    assert len(lines) == 4 and lines[-1] == (
        f"5 images: 2 converged, 1 did not converge, 2 failed; summary -> {out_csv}"
    )
    assert lines[0].startswith(f"{paths[0]}: height 0.25000 m") and "converged: yes" in lines[0]

    assert [np.max(d) for d, _, _ in fake_depth.calls] == pytest.approx([0.50, 0.52, 0.53, 0.54])
    for _, cam, kwargs in fake_depth.calls:
        assert cam.width == 48 and kwargs["robust"] == "huber" and kwargs["init"] is None

    rows = list(csv.DictReader(io.StringIO(out_csv.read_text())))
    assert [row["file"] for row in rows] == paths
    assert list(rows[0]) == [
        "file",
        "base_x",
        "base_y",
        "base_z",
        "axis_x",
        "axis_y",
        "axis_z",
        "height",
        "radius",
        "std_base_x",
        "std_base_y",
        "std_base_z",
        "std_axis_x",
        "std_axis_y",
        "std_axis_z",
        "std_height",
        "std_radius",
        "rms",
        "steps",
        "converged",
        "message",
    ]
    assert [row["converged"] for row in rows] == ["true", "true", "false", "false", "false"]
    assert [row["message"] for row in rows] == [
        "converged",
        "converged",
        "`depth` has 3 valid pixels; at least 20 are needed",
        MAX_STEPS_MESSAGE,
        corrupt.value.reason,
    ]
    for row, value in ((rows[0], 0.50), (rows[1], 0.52), (rows[3], 0.54)):
        record = json.loads((json_dir / f"{pathlib.Path(row['file']).stem}.json").read_text())
        # The CSV holds the JSON's numbers to the last digit (repr round-trips a float).
        assert float(row["height"]) == record["height"] == pytest.approx(value / 2, rel=1e-7)
        assert [float(row[f"base_{a}"]) for a in "xyz"] == record["base"]
        assert [float(row[f"axis_{a}"]) for a in "xyz"] == record["axis"]
        assert float(row["std_axis_y"]) == 5e-3 and float(row["std_radius"]) == np.inf
        assert float(row["rms"]) == 0.0015 and row["steps"] == "9"
    for row in rows[2], rows[4]:
        assert all(row[key] == "" for key in ("base_x", "height", "std_radius", "rms", "steps"))
    # One JSON and overlay per fitted image (converged or not); none for the failures.
    assert sorted(p.name for p in json_dir.iterdir()) == ["a.json", "b.json", "d.json"]
    assert sorted(p.name for p in overlay_dir.iterdir()) == [
        "a-overlay.png",
        "b-overlay.png",
        "d-overlay.png",
    ]
    assert _read_png(overlay_dir / "a-overlay.png").shape == (36, 48, 3)
    read_cone(json_dir / "a.json")
    # Inputs untouched, no temporaries left anywhere.
    after = _tree(tmp_path)
    assert {k: after[k] for k in inputs} == inputs
    assert not [name for name in after if "conefit-" in name or ".tmp-" in name]


def test_many_all_converged_quiet(capsys, fake_depth, tmp_path):
    camera, _ = _cameras(tmp_path)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, 0.5) for i in range(2)]
    code, out, err = _run(capsys, "fit", *paths, "--camera", camera, "--quiet")
    assert (code, out, err) == (0, "", "")
    assert len(fake_depth.calls) == 2


def test_pattern_and_one_camera_per_image(capsys, fake_depth, tmp_path):
    """A quoted pattern expands to its files in sorted order; with one --camera per image the
    i-th camera goes with the i-th image (the images differ in size, so a wrong pairing fails)."""
    camera_a, camera_b = _cameras(tmp_path)
    (tmp_path / "s").mkdir()
    _depth_file(tmp_path / "s" / "x2.npy", CAMERA_B, 0.52)
    _depth_file(tmp_path / "s" / "x1.npy", CAMERA, 0.50)
    single = _depth_file(tmp_path / "y.npy", CAMERA_B, 0.50)
    out_csv = tmp_path / "sum.csv"
    code, _, err = _run(
        capsys,
        "fit",
        str(tmp_path / "s" / "x*.npy"),
        "--camera",
        camera_a,
        "--camera",
        camera_b,
        single,
        "--camera",
        camera_b,
        "--csv",
        out_csv,
    )
    assert code == 0, err
    assert [(np.max(d), cam.width) for d, cam, _ in fake_depth.calls] == [
        (pytest.approx(0.50), 48),
        (pytest.approx(0.52), 40),
        (pytest.approx(0.50), 40),
    ]
    rows = list(csv.DictReader(out_csv.open()))
    assert [row["file"] for row in rows] == [
        str(tmp_path / "s" / "x1.npy"),
        str(tmp_path / "s" / "x2.npy"),
        single,
    ]

    # Pairing is by order: swapping the cameras puts each image beside a camera of another
    # size, which each image's row reports.
    code, _, err = _run(
        capsys,
        "fit",
        str(tmp_path / "s" / "x*.npy"),
        "--camera",
        camera_b,
        "--camera",
        camera_a,
        "--quiet",
    )
    assert code == 1
    assert err.count("image is 48x36 but the camera is 40x30") == 1
    assert err.count("image is 40x30 but the camera is 48x36") == 1


def test_pattern_of_one_image_is_a_batch(capsys, fake_depth, tmp_path):
    camera, _ = _cameras(tmp_path)
    _depth_file(tmp_path / "only.npy", CAMERA, 0.5)
    code, out, _ = _run(capsys, "fit", str(tmp_path / "o*.npy"), "--camera", camera)
    assert code == 0
    assert out.splitlines()[-1] == "1 image: 1 converged, 0 did not converge, 0 failed"


@pytest.mark.parametrize(
    "extra, expected",
    [
        (["{tmp}/nothing*.npy"], "nothing*.npy: no file matches this pattern"),
        (["--camera", "{cam}", "--camera", "{cam}"], "2 depth images but 3 --camera"),
        (["--json", "{tmp}/f.json"], "--json writes one image's fit; for several images"),
        (["--overlay", "{tmp}/f.png"], "use --overlay-dir DIR"),
        (["--csv", "{tmp}/a.npy"], "refusing to overwrite an input"),
        (["--csv", "{tmp}"], "is a directory"),
        (["--csv", "{tmp}/no/s.csv"], "does not exist"),
        (["--json-dir", "{tmp}/no/such"], "its parent directory does not exist"),
        (["--json-dir", "{tmp}/a.npy"], "must be a directory"),
        # The second image's camera is b.json, which b.npy's JSON would overwrite.
        (["--camera", "{tmp}/b.json", "--json-dir", "{tmp}"], "b.json: output is the input file"),
        (["{tmp}/sub/a.npy", "--json-dir", "{tmp}/out"], "would both write"),
        (["--fix", "height"], "--fix needs --init"),
    ],
)
def test_many_errors(capsys, fake_depth, tmp_path, extra, expected):
    camera, _ = _cameras(tmp_path)
    shutil.copy(camera, tmp_path / "b.json")
    a = _depth_file(tmp_path / "a.npy", CAMERA, 0.5)
    b = _depth_file(tmp_path / "b.npy", CAMERA, 0.5)
    (tmp_path / "sub").mkdir()
    _depth_file(tmp_path / "sub" / "a.npy", CAMERA, 0.5)
    before = _tree(tmp_path)
    argv = ["fit", a, b, "--camera", camera]
    argv += [x.replace("{tmp}", str(tmp_path)).replace("{cam}", camera) for x in extra]
    code, out, err = _run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.startswith("conefit fit: error: ") and err.count("\n") == 1, err
    assert expected in err, err
    assert _tree(tmp_path) == before and fake_depth.calls == []
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["sub"]


def test_many_interrupted(capsys, monkeypatch, fake_depth, tmp_path):
    """Ctrl-C during the third image: exit 130, and the CSV still holds every image, those
    not fitted marked as such; the JSONs already written stay."""
    camera, _ = _cameras(tmp_path)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, 0.5) for i in range(4)]

    def fit(depth, camera, **kwargs):
        if len(fake_depth.calls) == 2:
            raise KeyboardInterrupt
        return fake_depth(depth, camera, **kwargs)

    monkeypatch.setitem(sys.modules, "conefit._fit", types.SimpleNamespace(fit_depth=fit))
    out_csv, json_dir = tmp_path / "s.csv", tmp_path / "j"
    code, _, err = _run(
        capsys,
        "fit",
        *paths,
        "--camera",
        camera,
        "--csv",
        out_csv,
        "--json-dir",
        json_dir,
        "--quiet",
    )
    assert code == 130 and err == "conefit fit: interrupted\n"
    rows = list(csv.DictReader(out_csv.open()))
    assert [row["file"] for row in rows] == paths
    assert [row["converged"] for row in rows] == ["true", "true", "false", "false"]
    assert rows[2]["message"] == rows[3]["message"] == "interrupted before this image was fitted"
    assert sorted(p.name for p in json_dir.iterdir()) == ["0.json", "1.json"]


# ---------------------------------------------------------------------- in batches


def test_batches(capsys, fake_batch, fake_depth, tmp_path):
    """--batch-size 2 over five images of one size and a corrupt one: batches of two, the last
    padded with a copy of its image (one shape, one compilation); every image's own answer
    lands in its own row and JSON."""
    camera, _ = _cameras(tmp_path)
    values = (0.50, 0.52, 0.54, 0.56, 0.58)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, v) for i, v in enumerate(values)]
    (tmp_path / "bad.npy").write_bytes(b"not numpy")
    paths.insert(2, str(tmp_path / "bad.npy"))
    out_csv, json_dir = tmp_path / "s.csv", tmp_path / "j"
    code, out, err = _run(
        capsys,
        "fit",
        *paths,
        "--camera",
        camera,
        "--init",
        _cone_file(tmp_path),
        "--fix",
        "radius",
        "--open",
        "--batch-size",
        2,
        "--csv",
        out_csv,
        "--json-dir",
        json_dir,
    )
    assert code == 1
    assert err.count("\n") == 2 and "did not converge" in err and "bad.npy" in err
    assert fake_depth.calls == []
    # [0.50, 0.52], [bad: read fails; 0.54 alone, padded], [0.56, 0.58]
    batches = [[round(float(d.max()), 4) for d in depths] for depths, _, _ in fake_batch.calls]
    assert batches == [[0.50, 0.52], [0.54, 0.54], [0.56, 0.58]]
    for depths, cameras, kwargs in fake_batch.calls:
        assert depths.shape == (2, 36, 48) and [c.width for c in cameras] == [48, 48]
        assert set(kwargs) == {"init", "fixed", "capped", "noise"}
        assert (
            kwargs["fixed"] == ("radius",) and kwargs["capped"] is False and kwargs["noise"] is None
        )
    rows = list(csv.DictReader(out_csv.open()))
    assert [row["file"] for row in rows] == paths
    assert [row["height"] for row in rows] == [
        repr(float(np.float64(v) / 2)) if v else "" for v in (0.50, 0.52, 0, *values[2:])
    ]
    # Each image's own static fields (the fake counts steps up within a batch).
    assert [row["steps"] for row in rows] == ["9", "10", "", "9", "9", "10"]
    assert float(rows[1]["std_axis_z"]) == 6e-3 and float(rows[1]["std_radius"]) == np.inf
    assert [row["converged"] for row in rows] == ["true", "true", "false", "false", "true", "true"]
    assert len(list(json_dir.iterdir())) == 5
    assert json.loads((json_dir / "4.json").read_text())["height"] == pytest.approx(0.29)


def test_batch_refused_falls_back(capsys, fake_batch, fake_depth, tmp_path):
    """A batch the batch fitter refuses is fitted one by one, with a warning: the image at
    fault gets its own verdict, the others their fits."""
    camera, camera_b = _cameras(tmp_path)
    paths = [
        _depth_file(tmp_path / f"{i}.npy", CAMERA, v) for i, v in enumerate((0.50, 0.53, 0.52))
    ]
    # Another size starts a new run: its own batch, padded to the batch size.
    paths.append(_depth_file(tmp_path / "3.npy", CAMERA_B, 0.56))
    code, out, err = _run(
        capsys,
        "fit",
        *paths,
        "--camera",
        camera,
        "--camera",
        camera,
        "--camera",
        camera,
        "--camera",
        camera_b,
        "--quiet",
        "--batch-size",
        "8",
    )
    assert code == 1 and out == ""
    lines = err.splitlines()
    assert len(lines) == 2
    assert lines[0] == (
        "conefit fit: warning: fitting 3 images together failed (`depths[1]` "
        "has 3 valid pixels; at least 20); fitting them one by one"
    )
    assert lines[1] == (
        f"conefit fit: {paths[1]}: `depth` has 3 valid pixels; at least 20 are needed"
    )
    assert [np.max(d) for d, _, _ in fake_depth.calls] == pytest.approx([0.50, 0.53, 0.52])
    assert [(d.shape, len(c)) for d, c, _ in fake_batch.calls] == [
        ((4, 36, 48), 4),
        ((4, 30, 40), 4),
    ]


@pytest.mark.parametrize(
    "extra",
    [
        ["--robust", "huber"],
        ["--verbose"],
        ["--batch-size", "1"],
        ["--max-pixels", "3000"],
        ["--track"],
    ],
)
def test_one_by_one(capsys, fake_batch, fake_depth, tmp_path, extra):
    camera, _ = _cameras(tmp_path)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, 0.5) for i in range(2)]
    code, _, _ = _run(
        capsys, "fit", *paths, "--camera", camera, "--quiet", "--batch-size", "8", *extra
    )
    assert code == 0 and fake_batch.calls == [] and len(fake_depth.calls) == 2
    expected = int(extra[1]) if extra[0] == "--max-pixels" else None
    assert all(kwargs["max_pixels"] == expected for _, _, kwargs in fake_depth.calls)


class _FakeTrackedFitDepth(_FakeFitDepth):
    """_FakeFitDepth, except that an image of depth 0.55 does not converge from a start lower
    than 0.27 m (the cone of a frame before it, which leads it astray), and does from no guess
    and from CONE."""

    def __call__(self, depth, camera, **kwargs):
        result = super().__call__(depth, camera, **kwargs)
        init = kwargs["init"]
        if round(float(np.max(depth)), 4) == 0.55 and init is not None and init.height < 0.27:
            return _fake_result(float(result.cone.height), converged=False)
        return result


def test_track(capsys, monkeypatch, tmp_path):
    """--track: each image starts from the last converged fit; an image whose fit from there
    does not converge is fitted again from no guess, and one whose fit does not converge at
    all hands the next image no start."""
    fake = _FakeTrackedFitDepth()
    monkeypatch.setitem(sys.modules, "conefit._fit", types.SimpleNamespace(fit_depth=fake))
    monkeypatch.setitem(sys.modules, "conefit._batch", None)
    camera, _ = _cameras(tmp_path)
    values = (0.50, 0.52, 0.55, 0.54, 0.56)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, v) for i, v in enumerate(values)]
    code, out, err = _run(capsys, "fit", *paths, "--camera", camera, "--track")
    starts = [kwargs["init"] for _, _, kwargs in fake.calls]
    heights = [None if s is None else round(float(s.height), 4) for s in starts]
    # 0.52 from 0.50's fit; 0.55 from 0.52's, refused there and fitted again from no guess;
    # 0.54 from 0.55's, not converged either way; 0.56 from no guess.
    assert heights == [None, 0.25, 0.26, None, 0.275, None, None]
    assert [round(float(np.max(d)), 4) for d, _, _ in fake.calls] == [
        0.50, 0.52, 0.55, 0.55, 0.54, 0.54, 0.56,
    ]  # fmt: skip
    assert code == 1
    assert err == f"conefit fit: {paths[3]}: did not converge: {MAX_STEPS_MESSAGE}\n"
    assert out.splitlines()[-1] == (
        "5 images: 4 converged, 1 did not converge, 0 failed; 2 images fitted again from no "
        "guess (the previous fit's start did not converge)"
    )


def test_track_passes_over_an_image_the_fit_refuses(capsys, fake_depth, tmp_path):
    """--track: an image the fitter refuses (0.53, as one with no valid pixels: a dropped
    frame) fails in its row, is not counted as fitted again, and leaves the next image the
    last converged fit as its start."""
    camera, _ = _cameras(tmp_path)
    values = (0.50, 0.53, 0.52)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, v) for i, v in enumerate(values)]
    code, out, err = _run(capsys, "fit", *paths, "--camera", camera, "--track")
    starts = [kwargs["init"] for _, _, kwargs in fake_depth.calls]
    # 0.53 from 0.50's fit, refused, and from no guess, refused; 0.52 from 0.50's fit.
    assert [None if s is None else round(float(s.height), 4) for s in starts] == [
        None, 0.25, None, 0.25,
    ]  # fmt: skip
    assert code == 1 and err.startswith(f"conefit fit: {paths[1]}: `depth` has 3 valid pixels")
    assert out.splitlines()[-1] == "3 images: 2 converged, 0 did not converge, 1 failed"


class _FakeDriftingFitDepth(_FakeTrackedFitDepth):
    """_FakeTrackedFitDepth whose fits give the radius 1e-3 off the start's, as if rounding
    moved a fixed field."""

    def __call__(self, depth, camera, **kwargs):
        result = super().__call__(depth, camera, **kwargs)
        radius = np.asarray(kwargs["init"].radius) * 1.001
        return eqx.tree_at(lambda r: r.cone.radius, result, radius)


def test_track_falls_back_to_init(capsys, monkeypatch, tmp_path):
    """With --init, the first image and every fit again start from --init's cone; a field
    fixed by --fix starts every fit at --init's value, not at the previous fit's."""
    fake = _FakeDriftingFitDepth()
    monkeypatch.setitem(sys.modules, "conefit._fit", types.SimpleNamespace(fit_depth=fake))
    monkeypatch.setitem(sys.modules, "conefit._batch", None)
    camera, _ = _cameras(tmp_path)
    values = (0.5, 0.52, 0.55)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, v) for i, v in enumerate(values)]
    code, out, _ = _run(
        capsys, "fit", *paths, "--camera", camera, "--track", "--init", _cone_file(tmp_path),
        "--fix", "radius",
    )  # fmt: skip
    starts = [kwargs["init"] for _, _, kwargs in fake.calls]
    assert [round(float(s.height), 4) for s in starts] == [CONE["height"], 0.25, 0.26, 0.32]
    assert all(float(s.radius) == CONE["radius"] for s in starts)
    assert all(kwargs["fixed"] == ("radius",) for _, _, kwargs in fake.calls)
    assert code == 0 and "1 image fitted again from --init" in out.splitlines()[-1]


def test_default_fits_one_by_one_on_a_cpu_below_the_crossover(
    capsys, fake_batch, fake_depth, tmp_path, monkeypatch
):
    """No --batch-size: on a CPU, fewer images than AUTO_BATCH_IMAGES are fitted one by one."""
    from conefit import _cli_many

    monkeypatch.setattr(_cli_many.jax, "default_backend", lambda: "cpu")
    camera, _ = _cameras(tmp_path)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, 0.5) for i in range(3)]
    code, _, _ = _run(capsys, "fit", *paths, "--camera", camera, "--quiet")
    assert code == 0 and fake_batch.calls == [] and len(fake_depth.calls) == 3


@pytest.mark.parametrize("backend, threshold", [("cpu", 3), ("gpu", None)])
def test_default_batches_from_the_crossover_or_off_the_cpu(
    capsys, fake_batch, fake_depth, tmp_path, monkeypatch, backend, threshold
):
    """No --batch-size: AUTO_BATCH_IMAGES images and more, or a backend other than the CPU,
    are fitted AUTO_BATCH_SIZE at a time (all three here in one batch)."""
    from conefit import _cli_many

    if threshold is not None:
        monkeypatch.setattr(_cli_many, "AUTO_BATCH_IMAGES", threshold)
    monkeypatch.setattr(_cli_many.jax, "default_backend", lambda: backend)
    camera, _ = _cameras(tmp_path)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, 0.5) for i in range(3)]
    code, _, _ = _run(capsys, "fit", *paths, "--camera", camera, "--quiet")
    assert code == 0 and fake_depth.calls == []
    assert [d.shape[0] for d, _, _ in fake_batch.calls] == [3]


def test_batch_size_must_be_positive(capsys, fake_batch, tmp_path):
    camera, _ = _cameras(tmp_path)
    path = _depth_file(tmp_path / "a.npy", CAMERA, 0.5)
    code, out, err = _run(capsys, "fit", path, path, "--camera", camera, "--batch-size", "0")
    assert (code, out) == (2, "")
    assert err == "conefit fit: error: --batch-size must be an integer >= 1, got 0\n"


# ---------------------------------------------------------------------- progress bar


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar():
    """Images done, the rate from the first image's end on (its compile excluded) and the
    time left; cleared before any other line and at the end."""
    now = [0.0]
    stream = _Terminal()
    bar = Progress(4, stream, enabled=True, clock=lambda: now[0])
    assert stream.getvalue() == "\r0/4 [........................] 0:00 elapsed"
    now[0] = 30.0  # the first image took 30 s (compiling)
    bar.advance()
    assert stream.getvalue().endswith("\r1/4 [######..................] 0:30 elapsed")
    now[0] = 32.0  # the second 2 s: 0.5 images/s, 2 images (4 s) to go
    bar.advance()
    second = "2/4 [############............] 0.50 images/s, 0:04 left"
    assert stream.getvalue().endswith("\r" + second)
    printed, drawn = io.StringIO(), len(stream.getvalue())
    bar.write("a line", printed)
    assert printed.getvalue() == "a line\n"
    # Cleared (the old text overwritten by spaces), then redrawn.
    assert stream.getvalue()[drawn:] == "\r" + " " * len(second) + "\r" + "\r" + second
    now[0] = 36.0  # 2 images in 6 s since the first: 0.33 images/s, 3 s to go
    bar.advance()
    third = "3/4 [##################......] 0.33 images/s, 0:03 left"
    assert stream.getvalue().endswith("\r" + third)
    bar.close()
    assert stream.getvalue().endswith("\r" + third + "\r" + " " * len(third) + "\r")

    # Batches end several images at once: the rate counts from the first batch's end.
    now[0], stream = 0.0, _Terminal()
    bar = Progress(12, stream, enabled=True, clock=lambda: now[0])
    now[0] = 40.0
    bar.advance(4)
    now[0] = 44.0
    bar.advance(4)
    assert stream.getvalue().endswith("8/12 [################........] 1.00 images/s, 0:04 left")


def test_progress_bar_off():
    stream = _Terminal()
    bar = Progress(3, stream, enabled=False, clock=lambda: 0.0)
    bar.advance()
    bar.write("x", io.StringIO())
    bar.close()
    assert stream.getvalue() == ""


def test_progress_bar_only_on_a_terminal(capsys, monkeypatch, fake_depth, tmp_path):
    camera, _ = _cameras(tmp_path)
    paths = [_depth_file(tmp_path / f"{i}.npy", CAMERA, 0.5) for i in range(2)]
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert _cli.main(["fit", *paths, "--camera", camera]) == 0
    assert "\r0/2 [" in terminal.getvalue() and "\r1/2 [" in terminal.getvalue()
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert _cli.main(["fit", *paths, "--camera", camera, "--quiet"]) == 0
    assert terminal.getvalue() == ""


def test_duration():
    assert [duration(s) for s in (0, 59.4, 61, 3600 + 62, float("inf"))] == [
        "0:00",
        "0:59",
        "1:01",
        "1:01:02",
        "?",
    ]


# ---------------------------------------------------------------------- mask views


class _FakeFitMasks:
    def __init__(self, error=None, converged=True):
        self.calls, self.error, self.converged = [], error, converged

    def __call__(self, masks, cameras, **kwargs):
        self.calls.append((masks, cameras, kwargs))
        if self.error is not None:
            raise ValueError(self.error)
        return _fake_result(0.3, converged=self.converged)


@pytest.fixture
def fake_masks(monkeypatch):
    fake = _FakeFitMasks()
    monkeypatch.setitem(sys.modules, "conefit._fit_masks", types.SimpleNamespace(fit_masks=fake))
    return fake


def _mask_file(path, camera, rows=slice(5, 20)):
    mask = np.zeros((camera.height, camera.width), bool)
    mask[rows, 10:30] = True
    write_mask(path, mask)
    return str(path), mask


@pytest.fixture
def views(tmp_path):
    """Two masks and a depth image, of two camera sizes: (paths, cameras, arrays)."""
    camera_a, camera_b = _cameras(tmp_path)
    m1, mask1 = _mask_file(tmp_path / "m1.png", CAMERA)
    m3, mask3 = _mask_file(tmp_path / "m3.png", CAMERA_B, rows=slice(2, 9))
    d2 = _depth_file(tmp_path / "d2.npy", CAMERA_B, 0.6)
    return (m1, d2, m3), (camera_a, camera_b, camera_b), (mask1, mask3)


@pytest.mark.parametrize("converged", [True, False])
def test_mask_views(capsys, fake_masks, views, tmp_path, converged):
    (m1, d2, m3), (c1, c2, c3), (mask1, mask3) = views
    fake_masks.converged = converged
    out_json, overlay = tmp_path / "fit.json", tmp_path / "ov.png"
    code, out, err = _run(
        capsys,
        "fit",
        "--mask",
        m1,
        "--camera",
        c1,
        d2,
        "--camera",
        c2,
        "--mask",
        m3,
        "--camera",
        c3,
        "--init",
        _cone_file(tmp_path),
        "--fix",
        "height",
        "--open",
        "--noise",
        "0.002",
        "--json",
        out_json,
        "--overlay",
        overlay,
        "--depth-scale",
        "1000",
    )
    assert code == (0 if converged else 1), err
    assert ("did not converge" in err) == (not converged)
    assert out.splitlines()[0] == "3 views: 2 masks, 1 depth image"
    assert "rms 0.002 px (edge distance), 9 steps" in out  # fit_masks' rms is in pixels

    ((masks, cameras, kwargs),) = fake_masks.calls
    assert [c.width for c in cameras] == [48, 40, 40]
    np.testing.assert_array_equal(masks[0], mask1)
    np.testing.assert_array_equal(masks[2], mask3)
    assert masks[1] is None and masks[0].dtype == bool
    depths = kwargs.pop("depths")
    assert depths[0] is None and depths[2] is None
    np.testing.assert_array_equal(depths[1], np.full((30, 40), 0.6, np.float32))
    init = kwargs.pop("init")
    assert isinstance(init, conefit.Cone) and float(init.height) == CONE["height"]
    assert kwargs == {"fixed": ("height",), "capped": False, "noise": 0.002, "verbose": False}

    record = json.loads(out_json.read_text())
    assert record["height"] == pytest.approx(0.3) and record["converged"] is converged
    shapes = [_read_png(tmp_path / f"ov-view{i}.png").shape for i in range(3)]
    assert shapes == [(36, 48, 3), (30, 40, 3), (30, 40, 3)]
    assert not (tmp_path / "ov.png").exists()
    # The mask view shows its mask in grey on black, except where the fit's outline and axis
    # are drawn over it (a few dozen of the 864 pixels).
    image = _read_png(tmp_path / "ov-view0.png")
    assert np.mean(np.all(image[mask1] == 128, axis=-1)) > 0.5
    assert np.mean(np.all(image[~mask1] == 0, axis=-1)) > 0.5


def _cone_file(tmp_path):
    path = tmp_path / "cone.json"
    write_json(path, CONE)
    return str(path)


def test_one_mask_view(capsys, fake_masks, views, tmp_path):
    (m1, _, _), (c1, _, _), _ = views
    overlay = tmp_path / "ov.png"
    code, _, _ = _run(
        capsys,
        "fit",
        "--mask",
        m1,
        "--camera",
        c1,
        "--overlay",
        overlay,
        "--init",
        _cone_file(tmp_path),
        "--fix",
        "radius",
    )
    assert code == 0
    ((masks, cameras, kwargs),) = fake_masks.calls
    assert len(masks) == 1 and kwargs["depths"] is None and kwargs["fixed"] == ("radius",)
    assert _read_png(overlay).shape == (36, 48, 3)


@pytest.mark.parametrize(
    "argv, expected",
    [
        ("--mask {m1} --camera {c1} --mask {m3}", "2 views (2 --mask) but 1 --camera"),
        (
            "--mask {m1} --camera {c1} {d2} --mask {m3} --camera {c3}",
            "3 views (2 --mask and 1 depth image) but 2 --camera",
        ),
        (
            "--mask {m1} --camera {c1} --mask {m3} --camera {c1}",
            "m3.png: image is 40x30 but the camera is 48x36",
        ),
        ("{d2} --camera {c1} --mask {m1} --camera {c1}", "d2.npy: image is 40x30 but the camera"),
        (
            "--mask {d2} --camera {c3} --mask {m1} --camera {c1}",
            "d2.npy: float32 array; a mask .npy must be bool or integer",
        ),
        ("--mask {m1} --camera {c1} --robust huber", "--robust applies to fits of depth images"),
        (
            "--mask {m1} --camera {c1} --max-pixels 3000",
            "--max-pixels applies to fits of depth images",
        ),
        (
            "--mask {m1} --camera {c1} --mask {m3} --camera {c1} --noise 0.001",
            "--noise is the depth images' noise level, and these views are all --mask views",
        ),
        ("--mask {m1} --camera {c1} --csv {tmp}/s.csv", "--csv is for depth images fitted one by"),
        ("--mask {m1} --camera {c1} --track", "--track applies to fits of depth images alone"),
        ("--mask {m1} --camera {c1} --json-dir {tmp}", "--json-dir is for depth images"),
        ("--mask {m1} --camera {c1} --json {m1}", "refusing to overwrite an input"),
        # Two views write o-view0.png and o-view1.png, and the second view's mask is o-view1.png.
        (
            "--mask {m1} --camera {c1} --mask {tmp}/o-view1.png --camera {c1} "
            "--overlay {tmp}/o.png",
            "o-view1.png: output is the input file",
        ),
        ("--mask {tmp}/none.png --camera {c1} {d2} --camera {c3}", "none.png: no such file"),
        (
            "--mask {m1} --camera {c1}",
            "one mask view does not fix the cone's scale along the camera "
            "ray: give --init CONE.json with --fix height (or radius)",
        ),
    ],
)
def test_mask_view_errors(capsys, fake_masks, views, tmp_path, argv, expected):
    (m1, d2, m3), (c1, _, c3), _ = views
    shutil.copy(m1, tmp_path / "o-view1.png")
    argv = argv.format(m1=m1, d2=d2, m3=m3, c1=c1, c3=c3, tmp=tmp_path).split()
    before = _tree(tmp_path)
    code, out, err = _run(capsys, "fit", *argv)
    assert code == 2 and out == ""
    assert err.startswith("conefit fit: error: ") and err.count("\n") == 1, err
    assert expected in err, err
    assert _tree(tmp_path) == before and fake_masks.calls == []


def test_mask_fitter_refuses(capsys, monkeypatch, views, tmp_path):
    """fit_masks' refusal is one line, with the view it names by index named by file too."""
    (m1, d2, m3), (c1, c2, c3), _ = views
    fake = _FakeFitMasks(error="`masks[2]` is empty: no pixel is inside the silhouette.")
    monkeypatch.setitem(sys.modules, "conefit._fit_masks", types.SimpleNamespace(fit_masks=fake))
    before = _tree(tmp_path)
    code, out, err = _run(
        capsys,
        "fit",
        "--mask",
        m1,
        "--camera",
        c1,
        d2,
        "--camera",
        c2,
        "--mask",
        m3,
        "--camera",
        c3,
        "--json",
        tmp_path / "f.json",
    )
    assert code == 2 and out == ""
    assert err == (
        f"conefit fit: error: view 2 ({m3}) is empty: no pixel is inside the silhouette.\n"
    )
    assert _tree(tmp_path) == before


def test_mask_fitter_not_available(capsys, monkeypatch, views):
    (m1, _, _), (c1, _, _), _ = views
    monkeypatch.setitem(sys.modules, "conefit._fit_masks", None)
    code, out, err = _run(capsys, "fit", "--mask", m1, "--camera", c1, "--mask", m1, "--camera", c1)
    assert (code, out) == (2, "")
    assert err == "conefit fit: fitting masks is not available in this build\n"


# ---------------------------------------------------------------------- real fitters


def test_many_real(capsys, tmp_path):
    """The real fit_depth over three files: CONE's depth as .npy and as float32 TIFF (the same
    float32 metres), and an empty file. The fits are those of test_cli.py's real fit (from the
    truth, radius fixed, one by one), so its compiled programs serve these too; the batch path
    is covered around a stand-in above (a real batch compiles programs of its own)."""
    camera, _ = _cameras(tmp_path)
    cone_path = _cone_file(tmp_path)
    depth = np.asarray(jax.jit(conefit.render_depth)(conefit.Cone(**CONE), CAMERA))
    write_depth(tmp_path / "a.npy", depth)
    write_depth(tmp_path / "b.tiff", depth)
    (tmp_path / "c.npy").write_bytes(b"")
    paths = [str(tmp_path / name) for name in ("a.npy", "b.tiff", "c.npy")]
    out_csv, json_dir = tmp_path / "s.csv", tmp_path / "fits"
    code, out, err = _run(
        capsys,
        "fit",
        *paths,
        "--camera",
        camera,
        "--init",
        cone_path,
        "--fix",
        "radius",
        "--csv",
        out_csv,
        "--json-dir",
        json_dir,
        "--batch-size",
        "1",
    )
    assert code == 1 and err == f"conefit fit: {paths[2]}: empty file\n"
    rows = list(csv.DictReader(out_csv.open()))
    assert [row["converged"] for row in rows] == ["true", "true", "false"]
    assert rows[2]["message"] == "empty file"
    a, b = (read_cone(json_dir / f"{name}.json") for name in "ab")
    # The same float32 data in both files: the same fit, to the last bit.
    for name in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    # From the exact answer on exact (float32-stored) data the fit moves by rounding only;
    # 1e-5 m is float32 rounding of sub-metre depths with a wide margin (as in test_fit_real).
    np.testing.assert_allclose(np.asarray(a.base), CONE["base"], atol=1e-5)
    np.testing.assert_allclose(float(a.height), CONE["height"], atol=1e-5)
    assert float(rows[0]["radius"]) == pytest.approx(CONE["radius"], rel=1e-7)


def test_track_real(capsys, monkeypatch, tmp_path):
    """The real fit_depth over three frames of CONE moving 3 mm and turning 1 degree a frame,
    with --track: the second and third frames start from the fit before them, and each fit
    lands on its frame's cone (exact float32 data; from --init with the radius fixed, as
    test_many_real, whose compiled programs these are)."""
    from conefit import _cli_fitters

    calls = []
    real = _cli_fitters.load_fit_depth()

    def recording(depth, camera, **kwargs):
        calls.append(kwargs["init"])
        return real(depth, camera, **kwargs)

    monkeypatch.setattr(sys.modules["conefit._cli_many"], "load_fit_depth", lambda: recording)
    camera, _ = _cameras(tmp_path)
    axis = np.asarray(CONE["axis"]) / np.linalg.norm(CONE["axis"])
    across = np.cross(axis, [1.0, 0.0, 0.0])
    frames, paths = [], []
    for k in range(3):
        a = np.radians(k)
        cone = dict(CONE, base=list(np.asarray(CONE["base"]) + k * 3e-3 * np.array([1, 0.5, 0])),
                    axis=list(np.cos(a) * axis + np.sin(a) * across))  # fmt: skip
        frames.append(cone)
        depth = np.asarray(jax.jit(conefit.render_depth)(conefit.Cone(**cone), CAMERA))
        paths.append(str(tmp_path / f"f{k}.npy"))
        write_depth(paths[-1], depth)
    json_dir = tmp_path / "fits"
    code, out, err = _run(
        capsys, "fit", *paths, "--camera", camera, "--init", _cone_file(tmp_path),
        "--fix", "radius", "--json-dir", json_dir, "--track",
    )  # fmt: skip
    assert (code, err) == (0, ""), err
    assert out.splitlines()[-1] == "3 images: 3 converged, 0 did not converge, 0 failed"
    fits = [read_cone(json_dir / f"f{k}.json") for k in range(3)]
    assert calls[0].height == CONE["height"] and len(calls) == 3
    for start, fit in zip(calls[1:], fits):
        np.testing.assert_array_equal(np.asarray(start.base), np.asarray(fit.base))
    # 1e-5 m: float32 rounding of sub-metre depths with a wide margin, as in test_many_real.
    for fit, cone in zip(fits, frames):
        np.testing.assert_allclose(np.asarray(fit.base), cone["base"], atol=1e-5)
        np.testing.assert_allclose(np.asarray(fit.axis), cone["axis"], atol=1e-5)
        np.testing.assert_allclose(float(fit.height), cone["height"], atol=1e-5)


def _has_fit_masks():
    try:
        from conefit._fit_masks import fit_masks  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _has_fit_masks(), reason="conefit._fit_masks is not in this build")
def test_mask_views_real(capsys, tmp_path):
    """The real fit_masks on three 48x36 masks of CONE from cameras around it, from the truth:
    the fit stays within a pixel's footprint of the truth. At these distances (0.67-0.83 m,
    fx = 40) a pixel spans 17-21 mm; a mask holds the silhouette to a pixel, nothing finer.
    (Masks alone: a depth view beside them would compile the depth programs too; the mixed
    views are covered around a stand-in above.)"""
    cone = conefit.Cone(**CONE)
    target = np.asarray(cone.base) + 0.5 * np.asarray(cone.apex - cone.base)
    argv = []
    for i, eye in enumerate(([0.0, -0.4, -0.2], [0.6, 0.3, 0.4], [-0.6, 0.3, 0.5])):
        camera = conefit.Camera.look_at(
            eye=eye,
            target=target.tolist(),
            up=[0.0, 1.0, 0.0],
            fx=40.0,
            fy=40.0,
            cx=23.5,
            cy=17.5,
            width=48,
            height=36,
        )
        mask = np.asarray(jax.jit(conefit.render_mask)(cone, camera))
        # The whole silhouette in view, away from the border.
        assert mask.sum() > 100 and not (
            mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
        )
        write_mask(tmp_path / f"m{i}.png", mask)
        write_camera(tmp_path / f"c{i}.yaml", camera)
        argv += ["--mask", tmp_path / f"m{i}.png", "--camera", tmp_path / f"c{i}.yaml"]
    out_json = tmp_path / "fit.json"
    code, out, err = _run(
        capsys,
        "fit",
        *argv,
        "--init",
        _cone_file(tmp_path),
        "--json",
        out_json,
        "--overlay",
        tmp_path / "ov.png",
    )
    assert code == 0, err
    assert out.splitlines()[0] == "3 views: 3 masks, 0 depth images"
    fitted = read_cone(out_json)
    np.testing.assert_allclose(np.asarray(fitted.base), CONE["base"], atol=0.017)
    np.testing.assert_allclose(np.asarray(fitted.apex), np.asarray(cone.apex), atol=0.017)
    shapes = [_read_png(tmp_path / f"ov-view{i}.png").shape for i in range(3)]
    assert shapes == [(36, 48, 3)] * 3
