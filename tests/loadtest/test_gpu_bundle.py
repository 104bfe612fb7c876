"""The GPU bundle (``loadtest/gpu_bundle.py``): which wheels it holds, what an offline install takes
from it, and that every import in the project is accounted for. Wheels here are small files made
by the test; nothing reaches an index."""

from __future__ import annotations

import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement

from t2mem_loadtest import gpu_bundle as gb

ROOT = Path(__file__).resolve().parents[2]


def make_wheel(folder: Path, name: str, version: str, requires=(), tag="py3-none-any", pad=0) -> Path:
    """A wheel file with only its METADATA (and ``pad`` bytes of filler, stored uncompressed)."""
    folder.mkdir(parents=True, exist_ok=True)
    stem = name.replace("-", "_")
    path = folder / f"{stem}-{version}-{tag}.whl"
    meta = ["Metadata-Version: 2.1", f"Name: {name}", f"Version: {version}"]
    meta += [f"Requires-Dist: {r}" for r in requires]
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(f"{stem}-{version}.dist-info/METADATA", "\n".join(meta) + "\n")
        if pad:
            zf.writestr(f"{stem}/filler.bin", b"\0" * pad)
    return path


def reqs(*lines: str, group: str = "server") -> list[tuple[str, Requirement]]:
    return [(group, Requirement(line)) for line in lines]


def bundle_of(tmp_path: Path, *specs) -> dict[str, gb.Wheel]:
    for spec in specs:
        make_wheel(tmp_path / "bundle", *spec)
    return gb.read_wheels(tmp_path / "bundle")


# ---------------------------------------------------------------------------------------------
# imports and requirements


def test_every_third_party_import_is_required_or_left_out():
    requirements = [r for _, r in gb.project_requirements(gb.read_pyproject(ROOT))]
    assert gb.uncovered_imports(gb.third_party_imports(ROOT), requirements) == []


def test_an_import_nobody_requires_is_named_with_its_files(tmp_path):
    pkg = tmp_path / "server"
    pkg.mkdir()
    (pkg / "a.py").write_text("import os\nimport numpy as np\nfrom leftpad.core import pad\n")
    (pkg / "b.py").write_text("from . import a\nimport t2mem_server\nimport av\n")
    found = gb.third_party_imports(tmp_path, ["server"])
    assert found == {"numpy": {"server/a.py"}, "leftpad": {"server/a.py"}, "av": {"server/b.py"}}
    # av is LEFT_OUT, numpy required: only leftpad is unaccounted for
    assert gb.uncovered_imports(found, [Requirement("numpy>=1")]) == ["leftpad (server/a.py)"]


def test_import_names_map_to_their_distributions(tmp_path):
    (tmp_path / "client").mkdir()
    (tmp_path / "client" / "x.py").write_text(
        "import PIL.Image\nfrom grpc_health.v1 import health\n"
        "import google.protobuf\nimport prometheus_client\n"
    )
    assert set(gb.third_party_imports(tmp_path, ["client"])) == {
        "pillow",
        "grpcio-health-checking",
        "protobuf",
        "prometheus-client",
    }


def test_project_requirements_name_each_group():
    groups = {}
    for group, req in gb.project_requirements(gb.read_pyproject(ROOT)):
        groups.setdefault(group, set()).add(req.name)
    assert {"fastapi", "uvicorn", "grpcio-health-checking", "websockets", "redis"} <= groups["server"]
    assert "mujoco" in groups["sim"] and "grpcio" in groups["dependencies"] and "pytest" in groups["dev"]
    assert [r.name for _, r in gb.build_requirements(gb.read_pyproject(ROOT))] == ["setuptools", "wheel"]


def test_the_image_list_holds_what_the_gpu_machine_is_said_to_hold():
    for name in ("torch", "numpy", "grpcio", "protobuf", "msgpack", "safetensors", "transformers"):
        assert name in gb.ON_IMAGE
    for name in ("sentencepiece", "prometheus-client", "pytest", "pyarrow"):
        assert name in gb.ON_IMAGE
    for name in ("fastapi", "uvicorn", "websockets", "mujoco", "redis", "grpcio-reflection"):
        assert name not in gb.ON_IMAGE


# ---------------------------------------------------------------------------------------------
# wheels and the plan


def test_read_wheel_takes_name_version_and_requirements(tmp_path):
    path = make_wheel(tmp_path, "Typing-Inspection", "0.4.5", ["typing-extensions>=4.12", "x; extra == 'y'"])
    wheel = gb.read_wheel(path)
    assert (wheel.name, str(wheel.version)) == ("typing-inspection", "0.4.5")
    assert [str(r) for r in wheel.requires] == ["typing-extensions>=4.12", 'x; extra == "y"']


def test_two_versions_of_one_name_are_refused(tmp_path):
    make_wheel(tmp_path, "anyio", "4.0")
    make_wheel(tmp_path, "anyio", "4.1")
    with pytest.raises(ValueError, match="two wheels of anyio"):
        gb.read_wheels(tmp_path)
    assert str(gb.read_wheels_latest(tmp_path)["anyio"].version) == "4.1"


def test_held_versions_that_fit_are_kept_and_others_come_from_the_bundle(tmp_path):
    bundle = bundle_of(
        tmp_path,
        ("fastapi", "0.168", ["starlette>=1.6", "typing-extensions>=4.13"]),
        ("starlette", "1.11", ["anyio>=4"]),
        ("typing-extensions", "4.16"),
        ("anyio", "4.16"),
    )
    held = {"typing-extensions": "4.10", "anyio": "4.5", "numpy": "2.5.2"}
    p = gb.plan(reqs("fastapi>=0.110", "numpy>=1.24"), held, bundle)
    assert set(p.install) == {"fastapi", "starlette", "typing-extensions"}  # 4.10 < 4.13
    assert p.met == {"anyio": "4.5", "numpy": "2.5.2"}
    assert p.unmet == []


def test_a_name_alone_is_taken_to_satisfy_any_version(tmp_path):
    p = gb.plan(reqs("matplotlib>=3.8"), {"matplotlib": None}, {})
    assert p.met == {"matplotlib": None} and not p.install and not p.unmet


def test_unmet_requirements_say_what_is_held_and_bundled(tmp_path):
    bundle = bundle_of(tmp_path, ("grpcio", "1.80"))
    p = gb.plan(
        reqs("grpcio>=1.86", group="dependencies") + reqs("hypothesis>=6.100", group="dev"),
        {"grpcio": "1.75"},
        bundle,
    )
    assert p.unmet == [
        ("dependencies", "grpcio>=1.86 (for the project): holds 1.75, bundled 1.80"),
        ("dev", "hypothesis>=6.100 (for the project): holds none, not bundled"),
    ]


def test_markers_left_out_names_and_extras(tmp_path):
    bundle = bundle_of(
        tmp_path,
        ("mujoco", "4.0.1", ["mujoco-core==4.0.1", "mujoco-studio==4.0.1", "pyopengl; extra == 'gl'"]),
        ("mujoco-core", "4.0.1"),
        ("pyopengl", "4.0"),
    )
    p = gb.plan(
        reqs("mujoco[gl]==4.0.1", "av>=12", 'oldthing; python_version < "3.0"'), {}, bundle, gb.TARGET_ENV
    )
    assert set(p.install) == {"mujoco", "mujoco-core", "pyopengl"}
    assert p.left_out == {"mujoco-studio", "av"} and p.unmet == []
    assert set(gb.plan(reqs("mujoco==4.0.1"), {}, bundle).install) == {"mujoco", "mujoco-core"}


def test_a_later_stricter_requirement_replaces_a_held_version(tmp_path):
    bundle = bundle_of(tmp_path, ("packaging", "26.4"), ("tool", "1.0", ["packaging>=24"]))
    p = gb.plan(reqs("packaging", "tool"), {"packaging": "23.0"}, bundle)
    assert set(p.install) == {"tool", "packaging"} and "packaging" not in p.met and p.unmet == []


def test_a_choice_that_breaks_an_earlier_requirement_is_reported(tmp_path):
    bundle = bundle_of(tmp_path, ("packaging", "26.4"), ("tool", "1.0", ["packaging>=24"]))
    p = gb.plan(reqs("packaging<24", "tool"), {"packaging": "23.0"}, bundle)
    assert p.unmet == [("server", "packaging<24 (for the project): the plan takes 26.4")]


def test_select_bundles_what_the_image_lacks_the_fallbacks_and_small_pure_wheels(tmp_path):
    cache = tmp_path / "cache"
    make_wheel(cache, "fastapi", "0.168", ["anyio>=4", "numpy"])
    make_wheel(cache, "anyio", "4.16")  # on the image, pure and small: carried in case
    make_wheel(cache, "numpy", "2.5", tag="cp312-cp312-manylinux_2_17_x86_64")  # on the image, binary
    make_wheel(cache, "pygments", "2.21", pad=gb.SMALL_BYTES + 1)  # on the image, too big to carry
    make_wheel(cache, "grpcio", "1.86.1", tag="cp312-cp312-manylinux_2_17_x86_64")  # FALLBACK
    make_wheel(cache, "protobuf", "7.37", tag="cp310-abi3-manylinux2014_x86_64")
    make_wheel(cache, "typing-extensions", "4.16")
    make_wheel(cache, "setuptools", "84.2", ["packaging>=24"])
    make_wheel(cache, "wheel", "0.48")
    make_wheel(cache, "packaging", "26.4")  # the backend's, and on the image: carried for both
    wheels = gb.read_wheels(cache)
    p, runtime, build_only = gb.select(
        reqs("fastapi>=0.110", "grpcio>=1.86"), reqs("setuptools>=68", "wheel", group="build"), wheels
    )
    assert p.unmet == []
    assert set(runtime) == {"fastapi", "anyio", "grpcio", "protobuf", "typing-extensions", "packaging"}
    assert set(build_only) == {"setuptools", "wheel"}  # on the image, but never installed from here
    assert {"anyio", "numpy"} <= set(p.met)


def test_select_reports_a_fallback_the_download_lacks(tmp_path):
    make_wheel(tmp_path, "grpcio", "1.86.1")
    p, _, _ = gb.select(reqs("grpcio>=1.86"), [], gb.read_wheels(tmp_path))
    assert ("fallback", "protobuf: not in the download") in p.unmet


def test_install_refuses_a_target_it_did_not_make_and_changes_nothing(tmp_path):
    bundle = tmp_path / "bundle"
    make_wheel(bundle, "zz-unused", "1.0")
    (bundle / "manifest.json").write_text('{"build_only": []}')
    target = tmp_path / "site"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    assert gb.install(bundle, target) == 1
    assert [p.name for p in target.iterdir()] == ["keep.txt"]


def test_pip_download_asks_for_python_312_manylinux_binaries(tmp_path):
    command = gb.pip_download_command("python3.12", tmp_path, ["fastapi>=0.110"])
    assert command[:4] == ["python3.12", "-m", "pip", "download"]
    assert "--only-binary=:all:" in command and command[command.index("--python-version") + 1] == "3.12"
    platforms = [command[i + 1] for i, c in enumerate(command) if c == "--platform"]
    assert "manylinux_2_28_x86_64" in platforms and "manylinux2014_x86_64" in platforms
    assert command[-1] == "fastapi>=0.110"


def test_the_download_cache_stays_out_of_the_folder_that_travels(tmp_path):
    dest = tmp_path / "build" / "gpu-bundle"
    cache = gb.download_cache(dest)
    assert cache == tmp_path / "build" / "gpu-bundle-cache"
    assert dest not in cache.parents and cache != dest
