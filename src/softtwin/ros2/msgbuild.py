"""Build the one ROS 2 interface package that PyPI lacks: ``tf2_msgs`` (``TFMessage``).

The ROS 2 message wheels on PyPI (``ros-geometry-msgs``, ``ros-sensor-msgs``, ...) cover
everything the bridge publishes except ``tf2_msgs/msg/TFMessage``, the type of ``/tf`` and
``/tf_static``. This module generates it with the official rosidl generators (installed as
dependencies of those wheels), compiles it with the system C/C++ compiler against the
headers and libraries those wheels put into the environment's prefix, and installs it as a
wheel named ``softtwin-tf2-msgs`` laid out exactly like the PyPI ones (Python package in
site-packages, libraries in ``<prefix>/lib``, ament index entries in ``<prefix>/share``).

The message definition is the upstream one (``geometry_msgs/TransformStamped[] transforms``),
so the DDS type name (``tf2_msgs::msg::dds_::TFMessage_``) and the RIHS01 type hash are those
of every ROS 2 installation: RViz, ``ros2 topic echo /tf`` and tf2 listeners see ordinary TF.

Usage::

    python -m softtwin.ros2.msgbuild            # build and install (no-op when importable)
    python -m softtwin.ros2.msgbuild --force    # rebuild
    python -m softtwin.ros2.msgbuild --wheel-dir dist --no-install

Needs ``gcc``/``g++`` and the Python headers (``python3-dev``); takes about half a minute.
"""

from __future__ import annotations

import argparse
import base64
import concurrent.futures
import contextlib
import csv
import hashlib
import io
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import zipfile
from pathlib import Path

PACKAGE = "tf2_msgs"
DIST_NAME = "softtwin_tf2_msgs"
DIST_VERSION = "1.0.0"  # of this build; the message definition is unchanged since ROS 2 Foxy

TF_MESSAGE_IDL = """\
// generated from rosidl_adapter/resource/msg.idl.em
// with input from tf2_msgs/msg/TFMessage.msg
// generated code does not contain a copyright notice

#include "geometry_msgs/msg/TransformStamped.idl"

module tf2_msgs {
  module msg {
    struct TFMessage {
      sequence<geometry_msgs::msg::TransformStamped> transforms;
    };
  };
};
"""

TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"

PACKAGE_XML = """\
<?xml version="1.0"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>{version}</version>
  <description>tf2_msgs/msg/TFMessage, built by softtwin from the upstream definition.</description>
  <maintainer email="softtwin@localhost">softtwin</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
</package>
"""

#: (library name, sources (relative to the generation folder), libraries it links)
_DEPS_C = [
    "geometry_msgs__rosidl_generator_c",
    "std_msgs__rosidl_generator_c",
    "builtin_interfaces__rosidl_generator_c",
    "rosidl_runtime_c",
    "rcutils",
]


def is_available() -> bool:
    """Whether ``tf2_msgs.msg.TFMessage`` imports with a usable type support."""
    code = (
        "from tf2_msgs.msg import TFMessage; TFMessage.__class__.__import_type_support__(); "
        "import sys; sys.exit(0 if TFMessage.__class__._TYPE_SUPPORT is not None else 1)"
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def _generate(src: Path, gen: Path, prefix: Path) -> None:
    os.environ.setdefault("AMENT_PREFIX_PATH", str(prefix))
    from rosidl_generator_c.cli import GenerateC
    from rosidl_generator_py.cli import GeneratePython
    from rosidl_typesupport_c.cli import GenerateCTypesupport
    from rosidl_typesupport_fastrtps_c.cli import GenerateFastRTPSCTypesupport
    from rosidl_typesupport_introspection_c.cli import GenerateIntrospectionCTypesupport

    files = [f"{src}:msg/TFMessage.idl"]
    include = [str(prefix / "share")]
    for ext in (
        GenerateC("c"),
        GenerateCTypesupport("typesupport_c"),
        GenerateFastRTPSCTypesupport("typesupport_fastrtps_c"),
        GenerateIntrospectionCTypesupport("typesupport_introspection_c"),
        GeneratePython("py", typesupport_implementations=["rosidl_typesupport_c"]),
    ):
        ext.generate(PACKAGE, files, include, output_path=gen / ext.name)


def _layout_headers(gen: Path, inc: Path) -> None:
    """Copy the generated headers to ``inc/tf2_msgs/msg/...`` (how the sources include them)."""
    for part in ("c", "typesupport_fastrtps_c", "typesupport_introspection_c"):
        for h in (gen / part).rglob("*.h"):
            dst = inc / PACKAGE / h.relative_to(gen / part)
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(h, dst)


def _compile(
    out: Path,
    sources: list[Path],
    libs: list[str],
    includes: list[Path],
    lib_dirs: list[Path],
    rpath: str,
    cxx: bool,
    strict: bool = True,
) -> None:
    compiler = os.environ.get("CXX", "g++") if cxx else os.environ.get("CC", "gcc")
    cmd = [compiler, "-shared", "-fPIC", "-O2", "-w", "-o", str(out)]
    cmd += [f"-I{p}" for p in includes]
    cmd += [str(s) for s in sources]
    cmd += [f"-L{p}" for p in lib_dirs]
    cmd += [f"-Wl,-rpath,{rpath}"]
    if strict:  # every symbol resolved now, not at dlopen time
        cmd.append("-Wl,--no-undefined")
    cmd += [f"-l{lib}" for lib in libs]
    if cxx:
        cmd.append("-std=c++17")
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"compiling {out.name} failed:\n{' '.join(cmd)}\n{r.stderr}")


def build_wheel(wheel_dir: Path, prefix: Path | None = None) -> Path:
    """Generate, compile and pack ``tf2_msgs`` into a wheel; return the wheel's path.

    Parameters
    ----------
    wheel_dir : Path
        folder the wheel is written to.
    prefix : Path, optional
        the ROS 2 (Python) installation with ``rosidl`` and ``geometry_msgs`` (default
        ``sys.prefix``).
    """
    prefix = Path(prefix or sys.prefix)
    import numpy

    with tempfile.TemporaryDirectory(prefix="softtwin-tf2-msgs-") as tmp_dir:
        tmp = Path(tmp_dir)
        src, gen, inc, lib = tmp / "src", tmp / "gen", tmp / "include", tmp / "lib"
        (src / "msg").mkdir(parents=True)
        (src / "msg" / "TFMessage.idl").write_text(TF_MESSAGE_IDL)
        noise = io.StringIO()  # rosidl_cli complains about duplicate entry points: harmless
        try:
            with contextlib.redirect_stderr(noise), contextlib.redirect_stdout(noise):
                _generate(src, gen, prefix)
        except Exception:
            sys.stderr.write(noise.getvalue())
            raise
        _layout_headers(gen, inc)
        lib.mkdir()
        py_dir = tmp / "py" / PACKAGE
        py_dir.mkdir(parents=True)

        includes = [inc, prefix / "include"] + sorted(p for p in (prefix / "include").iterdir() if p.is_dir())
        includes += [Path(sysconfig.get_paths()["include"]), Path(numpy.get_include())]
        lib_dirs = [lib, prefix / "lib"]
        rp = "$ORIGIN"
        jobs = [
            (
                lib / "libtf2_msgs__rosidl_generator_c.so",
                sorted((gen / "c" / "msg" / "detail").glob("*.c")),
                _DEPS_C,
                rp,
                False,
            ),
            (
                lib / "libtf2_msgs__rosidl_typesupport_introspection_c.so",
                sorted((gen / "typesupport_introspection_c").rglob("*.c")),
                [
                    "tf2_msgs__rosidl_generator_c",
                    "geometry_msgs__rosidl_typesupport_introspection_c",
                    "rosidl_typesupport_introspection_c",
                ]
                + _DEPS_C,
                rp,
                False,
            ),
            (
                lib / "libtf2_msgs__rosidl_typesupport_fastrtps_c.so",
                sorted((gen / "typesupport_fastrtps_c").rglob("*.cpp")),
                [
                    "tf2_msgs__rosidl_generator_c",
                    "geometry_msgs__rosidl_typesupport_fastrtps_c",
                    "rosidl_typesupport_fastrtps_c",
                    "rosidl_typesupport_fastrtps_cpp",
                    "fastcdr",
                    "rmw",
                ]
                + _DEPS_C,
                rp,
                True,
            ),
            (
                lib / "libtf2_msgs__rosidl_typesupport_c.so",
                sorted((gen / "typesupport_c").rglob("*.cpp")),
                ["tf2_msgs__rosidl_generator_c", "rosidl_typesupport_c"] + _DEPS_C,
                rp,
                True,
            ),
        ]
        # the generator_c library must exist before the others link against it
        first, rest = jobs[0], jobs[1:]
        _compile(first[0], first[1], first[2], includes, lib_dirs, first[3], first[4])
        with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
            for job in [pool.submit(_compile, o, s, libs, includes, lib_dirs, r, x) for o, s, libs, r, x in rest]:
                job.result()
        _compile(
            lib / "libtf2_msgs__rosidl_generator_py.so",
            [gen / "py" / "msg" / "_tf_message_s.c"],
            ["tf2_msgs__rosidl_generator_c", "geometry_msgs__rosidl_generator_py"] + _DEPS_C,
            includes,
            lib_dirs,
            rp,
            False,
            strict=False,
        )
        # the Python extension lives in site-packages/tf2_msgs: <prefix>/lib is ../../..
        _compile(
            py_dir / "tf2_msgs_s__rosidl_typesupport_c.so",
            [gen / "py" / "_tf2_msgs_s.ep.rosidl_typesupport_c.c"],
            [
                "tf2_msgs__rosidl_generator_py",
                "tf2_msgs__rosidl_typesupport_c",
                "tf2_msgs__rosidl_generator_c",
                "rosidl_typesupport_c",
            ]
            + _DEPS_C,
            includes,
            lib_dirs,
            "$ORIGIN/../../..",
            False,
            strict=False,
        )
        (py_dir / "__init__.py").write_text("")
        (py_dir / "msg").mkdir()
        for f in (gen / "py" / "msg").glob("*.py"):
            shutil.copy2(f, py_dir / "msg" / f.name)

        data = f"{DIST_NAME}-{DIST_VERSION}.data/data"
        files: dict[str, bytes] = {}
        for f in sorted(py_dir.rglob("*")):
            if f.is_file():
                files[f"{PACKAGE}/{f.relative_to(py_dir)}"] = f.read_bytes()
        for f in sorted(lib.glob("*.so")):
            files[f"{data}/lib/{f.name}"] = f.read_bytes()
        share = f"{data}/share"
        files[f"{share}/ament_index/resource_index/packages/{PACKAGE}"] = b""
        index = f"{share}/ament_index/resource_index"
        files[f"{index}/rosidl_interfaces/{PACKAGE}"] = b"msg/TFMessage.idl\nmsg/TFMessage.msg\n"
        files[f"{share}/{PACKAGE}/package.xml"] = PACKAGE_XML.format(version=DIST_VERSION).encode()
        files[f"{share}/{PACKAGE}/msg/TFMessage.idl"] = TF_MESSAGE_IDL.encode()
        files[f"{share}/{PACKAGE}/msg/TFMessage.msg"] = TF_MESSAGE_MSG.encode()
        for j in gen.rglob("TFMessage.json"):
            files[f"{share}/{PACKAGE}/msg/TFMessage.json"] = j.read_bytes()
            break
        tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
        plat = sysconfig.get_platform().replace("-", "_").replace(".", "_")
        wheel_dir.mkdir(parents=True, exist_ok=True)
        path = wheel_dir / f"{DIST_NAME}-{DIST_VERSION}-{tag}-{tag}-{plat}.whl"
        _write_wheel(path, files, tag, plat)
        return path


def _write_wheel(path: Path, files: dict[str, bytes], tag: str, plat: str) -> None:
    info = f"{DIST_NAME}-{DIST_VERSION}.dist-info"
    files = dict(files)
    files[f"{info}/METADATA"] = (
        "Metadata-Version: 2.1\n"
        f"Name: {DIST_NAME.replace('_', '-')}\n"
        f"Version: {DIST_VERSION}\n"
        "Summary: tf2_msgs/msg/TFMessage for the PyPI ROS 2 wheels, built locally by softtwin\n"
        "License: BSD-3-Clause\n"
        "Requires-Dist: ros-geometry-msgs\n"
    ).encode()
    files[f"{info}/WHEEL"] = (
        f"Wheel-Version: 1.0\nGenerator: softtwin.ros2.msgbuild\nRoot-Is-Purelib: false\nTag: {tag}-{tag}-{plat}\n"
    ).encode()
    files[f"{info}/top_level.txt"] = f"{PACKAGE}\n".encode()
    record = io.StringIO()
    w = csv.writer(record, lineterminator="\n")
    for name, blob in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(blob).digest()).rstrip(b"=").decode()
        w.writerow([name, f"sha256={digest}", len(blob)])
    w.writerow([f"{info}/RECORD", "", ""])
    files[f"{info}/RECORD"] = record.getvalue().encode()
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, blob in files.items():
            zi = zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0))
            zi.external_attr = (0o755 if name.endswith(".so") else 0o644) << 16
            zi.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(zi, blob)


def main(argv: list[str] | None = None) -> int:
    """``python -m softtwin.ros2.msgbuild [--force] [--wheel-dir DIR] [--no-install]``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).
    """
    ap = argparse.ArgumentParser(prog="python -m softtwin.ros2.msgbuild", description=__doc__.splitlines()[0])
    ap.add_argument("--force", action="store_true", help="rebuild even if tf2_msgs already imports")
    ap.add_argument("--wheel-dir", type=Path, help="keep the wheel in this folder (default: a temporary one)")
    ap.add_argument("--no-install", action="store_true", help="only build the wheel")
    args = ap.parse_args(argv)
    if not args.force and not args.no_install and is_available():
        print("tf2_msgs is already installed")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        wheel = build_wheel(args.wheel_dir or Path(tmp))
        print(f"built {wheel}")
        if not args.no_install:
            subprocess.run(
                [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--force-reinstall", str(wheel)],
                check=True,
            )
            if not is_available():
                print("tf2_msgs was installed but does not import", file=sys.stderr)
                return 1
            print("installed tf2_msgs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
