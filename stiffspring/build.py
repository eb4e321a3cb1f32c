"""Build stiffspring's FMUs and SSPs: ``stiffspring build [--out DIR]``; export a scene: ``--scene F --name N``.

The same as ``python build_fmu.py [--out DIR]`` in a checkout (``--dest`` is the older name of ``--out``). From a checkout
the sources are the checkout's and the default folder its ``dist/``; from an
installed package they are the installed ``integrator`` and ``fmu_src``
packages and the loader and SSD that pip put under ``<prefix>/share/stiffspring``,
and the default folder is ``dist/`` in the current directory.

pythonfmu loads a slave by module name and caches it in ``sys.modules``; two
FMUs whose slave modules (or bundled packages) share a name run the first
one's code (see the pythonfmu defects in docs/development.md). So each FMU's resources hold

* ``stiffspring_<fmu>_<digest>/`` -- this repository's ``integrator`` and
  ``fmu_src`` packages, where ``<digest>`` hashes their sources, so only
  identical code ever shares a name; ``from integrator ...`` lines in
  ``fmu_src`` become relative imports of the bundled copy. The FMU's name is
  part of it because a package, once imported, keeps looking for its
  submodules in the folder it was first imported from: fmpy deletes that
  folder after a run, and a second FMU sharing the package name would then
  fail to import its own slave module;
* ``<fmu>_<digest>.py`` -- a small slave module importing the slave class
  (and working around a reference-count bug of pythonfmu 0.7.0's loader, see
  ``fmu_src.slave_support.hold_loader_reference``).

The model description is then post-checked to carry the capability flags.

Native hosts (a C/C++ program that ``dlopen``s ``binaries/linux64/<fmu>.so``,
e.g. fmusim or OMSimulator's binary) have no Python in their process, and
pythonfmu's library expects one. So, where a C compiler is found, the linux64
binary becomes ``native/python_loader.c`` (it starts the Python this FMU was
built with when the process has none, then forwards every FMI call) and
pythonfmu's library moves beside it as ``<fmu>-pythonfmu.so``;
``resources/stiffspring-python.cfg`` records that Python (its libpython, home
and site-packages). Python hosts are unaffected: the loader sees the running
interpreter and loads nothing else. Without a compiler the FMU is built for
Python hosts only, and the build says so.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import keyword
import os
import re
import shutil
import site
import subprocess
import sys
import sysconfig
import tempfile
import textwrap
import zipfile
from pathlib import Path

from pythonfmu import FmuBuilder

from .locations import DATA, fmu_folder

PACKAGES = ("integrator", "fmu_src")
#: What an FMU needs in the host's Python, which runs it (pyproject.toml's dependencies that the
#: bundled code imports; a test keeps the two in step): named in the error when one is missing.
RUNTIME_REQUIREMENTS = ("numpy>=1.24", "scipy>=1.12", "pythonfmu==0.7.0", "pyamg>=5.0", "numba>=0.60")


def package_folder(package: str) -> Path:
    """The folder of an importable package (the checkout's, or the installed one), without importing it."""
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(f"build_fmu: the package {package!r} is not importable; install stiffspring")
    return Path(list(spec.submodule_search_locations)[0])

#: FMU name -> (module in fmu_src, slave class).
FMUS = {
    "ParticleOnLine": ("particle_on_line", "ParticleOnLine"),
    "DragController": ("drag_controller", "DragController"),
    "MassSpring": ("mass_spring", "MassSpring"),
    "CraneTip": ("crane_tip", "CraneTip"),
}
#: Scene files exported as FMUs of their own by the default build: FMU name -> scene file in pipelines/.
SCENES = {"Tether": "tether.json"}

#: SSP archives: name -> (system structure in pipelines/, FMUs it references).
SSPS = {
    "DraggedParticle": ("DraggedParticle.ssd", ("ParticleOnLine", "DragController")),
    "TetheredLoad": ("TetheredLoad.ssd", ("CraneTip", "Tether")),
}

#: The loader that lets native hosts run the FMUs, and the FMI 2.0 headers it is compiled with.
NATIVE_LOADER = DATA / "native" / "python_loader.c"
FMI2_HEADERS = DATA / "native" / "fmi2"
#: Where the loader looks for the recorded Python, relative to the FMU's root.
PYTHON_CONFIG = "resources/stiffspring-python.cfg"
LINUX_BINARIES = "binaries/linux64"
REAL_LIBRARY_SUFFIX = "-pythonfmu.so"  # must match native/python_loader.c

ABSOLUTE_IMPORT = re.compile(r"^(\s*)from integrator(\.| )", re.MULTILINE)


def source_digest() -> str:
    """Hash of every bundled source file (names and contents)."""
    digest = hashlib.sha256()
    for package in PACKAGES:
        folder = package_folder(package)
        for path in sorted(folder.rglob("*.py")):
            digest.update(str(path.relative_to(folder.parent)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def stage_bundle(staging: Path, bundle_name: str) -> Path:
    """Copy the packages into ``staging/bundle_name`` with fmu_src's imports made relative."""
    bundle = staging / bundle_name
    bundle.mkdir()
    (bundle / "__init__.py").write_text('"""stiffspring code bundled into an FMU by build_fmu.py."""\n')
    for package in PACKAGES:
        shutil.copytree(package_folder(package), bundle / package, ignore=shutil.ignore_patterns("__pycache__"))
    for path in (bundle / "fmu_src").rglob("*.py"):
        text = ABSOLUTE_IMPORT.sub(r"\1from ..integrator\2", path.read_text())
        if re.search(r"^\s*import integrator", text, re.MULTILINE):
            raise SystemExit(f"{path.name}: use 'from integrator import ...' so the bundle can rewrite it")
        path.write_text(text)
    return bundle


def build(fmu_name: str, dest: Path) -> Path:
    """Build one of the project's FMUs (:data:`FMUS`) into ``dest``."""
    module, class_name = FMUS[fmu_name]
    return _build(fmu_name, module, source_digest(), f"from {{bundle}}.fmu_src.{module} import {class_name}", (), dest)


#: The OSP-IS description beside an FMU with ports: libcosim reads ``<model>_OspModelDescription.xml``.
OSP_SUFFIX = "_OspModelDescription.xml"

#: An exported scene's FMU name: a Python class name and an FMI model identifier (a C symbol prefix).
FMU_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")


def build_scene(scene: Path, fmu_name: str, dest: Path) -> Path:
    """Export the scene file ``scene`` (with ports) as ``dest/<fmu_name>.fmu``, the scene in its resources,
    and its OSP-IS description as ``dest/<fmu_name>_OspModelDescription.xml`` (libcosim reads it there)
    and in the FMU's resources.

    Raises SystemExit with the reason: a name that is not an FMU name, a scene that cannot be
    loaded (the field and the problem) or that has no ports.
    """
    if not FMU_NAME.fullmatch(fmu_name) or fmu_name in FMUS or keyword.iskeyword(fmu_name):
        raise SystemExit(f"stiffspring build: --name {fmu_name!r} must be a name of letters, digits and _ starting "
                         f"with a letter (at most 64; not {', '.join(FMUS)}): it names the FMU's class and binary")
    bundle_scene = _checked_scene(scene)
    digest = hashlib.sha256((source_digest() + hashlib.sha256(bundle_scene).hexdigest()).encode()).hexdigest()[:12]
    resource = f"{fmu_name}_scene.json"
    with tempfile.TemporaryDirectory(prefix="stiffspring_scene_") as tmp:
        scene_copy = Path(tmp) / resource
        scene_copy.write_bytes(bundle_scene)
        return _build(fmu_name, fmu_name.lower(), digest,
                      f"from {{bundle}}.fmu_src.scene_fmu import scene_slave\n"
                      f"from pathlib import Path\n"
                      f"{fmu_name} = scene_slave({fmu_name!r}, Path(__file__).with_name({resource!r}))",
                      (scene_copy,), dest)


def _checked_scene(scene: Path) -> bytes:
    """The scene file's bytes, once it loads and has ports (SystemExit naming the problem otherwise)."""
    from integrator import SceneError, load_scene  # (the scene's own checks, as the FMU will make them)

    try:
        setup = load_scene(str(scene))
    except SceneError as error:
        raise SystemExit(f"stiffspring build: --scene {str(scene)!r}: {error}") from None
    if not setup.scene.ports:
        raise SystemExit(f"stiffspring build: --scene {str(scene)!r} declares no `ports` or `probes`; a scene dragged "
                         "at its handle runs in MassSpring.fmu (its `scene` parameter)")
    return Path(scene).read_bytes()


def _build(fmu_name: str, module: str, digest: str, slave_import: str, resources, dest: Path) -> Path:
    """Build ``dest/<fmu_name>.fmu`` from a slave module importing its class by ``slave_import`` (with
    ``{bundle}`` for the bundled packages), ``resources`` beside it. A class with ports (``OSP_PORTS``)
    also gets its OSP-IS description, beside the FMU (where libcosim looks) and in its resources."""
    bundle_name = f"stiffspring_{module.replace('_', '')}_{digest}"
    with tempfile.TemporaryDirectory(prefix="stiffspring_build_") as tmp:
        staging = Path(tmp)
        bundle = stage_bundle(staging, bundle_name)
        for resource in resources:
            shutil.copy(resource, staging / Path(resource).name)
        script = staging / f"{module}_{digest}.py"
        install = " ".join(f"'{requirement}'" for requirement in RUNTIME_REQUIREMENTS)
        # (the slave's import inside the try: a missing dependency is named either way)
        imports = textwrap.indent(slave_import.format(bundle=bundle_name), " " * 4)
        script.write_text(f'''"""{fmu_name} slave module, generated by stiffspring build."""
import sys

try:
{imports}
    from {bundle_name}.fmu_src.slave_support import hold_loader_reference
except ModuleNotFoundError as missing:
    # The host's own Python runs the FMU: say what it lacks and how to add it, on stderr
    # too (pythonfmu passes its fatal message on only to a host that enabled logging).
    message = (f"{fmu_name}.fmu runs in the host's own Python ({{sys.executable}}), which lacks the "
               f"package {{missing.name.partition('.')[0]!r}}: the host's Python needs stiffspring's "
               f"dependencies. Install them into it with: {{sys.executable}} -m pip install {install}")
    print(f"stiffspring: {{message}}", file=sys.stderr)
    raise ModuleNotFoundError(message, name=missing.name) from None

# pythonfmu 0.7.0's loader releases this module's namespace once per
# instance; see hold_loader_reference.
hold_loader_reference(globals())
''')
        try:
            fmu = FmuBuilder.build_FMU(
                script,
                dest=dest / f"{fmu_name}.fmu",
                project_files=[bundle, *(staging / Path(resource).name for resource in resources)],
                canGetAndSetFMUstate=True,
                canSerializeFMUstate=True,
            )
            slave_class = getattr(sys.modules[script.stem], fmu_name)
            if getattr(slave_class, "OSP_PORTS", None):
                osp = importlib.import_module(f"{bundle_name}.fmu_src.osp")
                description = dest / f"{fmu_name}{OSP_SUFFIX}"
                description.write_bytes(osp.osp_model_description(slave_class))
            else:
                description = None
        finally:
            # The builder imported the staged modules from this temporary folder;
            # left in sys.modules they would shadow the FMU's own copy in this
            # process and look for submodules in a folder that is gone.
            for name in [m for m in sys.modules if m.split(".")[0] in (bundle_name, script.stem)]:
                del sys.modules[name]
    add_native_loader(Path(fmu), fmu_name)
    if description is not None:
        with zipfile.ZipFile(fmu, "a", zipfile.ZIP_DEFLATED) as archive:
            archive.write(description, f"resources/{description.name}")
    return Path(fmu)


def recorded_python() -> dict[str, str] | None:
    """The Python running this build, as the loader needs it (None, with the reason printed, if it cannot embed)."""
    libdir, soname = sysconfig.get_config_var("LIBDIR"), sysconfig.get_config_var("INSTSONAME")
    libpython = Path(libdir or "", soname or "")
    if not soname or ".so" not in soname or not libpython.is_file():
        print(f"build_fmu: this Python has no shared libpython ({libpython}); the FMUs run in Python hosts only",
              file=sys.stderr)
        return None
    # pythonfmu starts the interpreter with these as PYTHONHOME and PYTHONPATH
    home = sys.base_prefix if sys.base_prefix == sys.base_exec_prefix else f"{sys.base_prefix}:{sys.base_exec_prefix}"
    return {
        "libpython": str(libpython),
        "home": home,
        "path": os.pathsep.join(site.getsitepackages()),
        "version": f"{sys.version_info.major}.{sys.version_info.minor}",
    }


def c_compiler() -> str | None:
    """The C compiler to build the native loader with: $CC, else cc, gcc or clang on PATH."""
    candidates = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    return next((found for name in candidates if (found := shutil.which(name))), None)


def compile_native_loader(output: Path) -> bool:
    compiler = c_compiler()
    if compiler is None:
        print("build_fmu: no C compiler ($CC, cc, gcc or clang); the FMUs run in Python hosts only, "
              "not in native (C/C++) FMI tools", file=sys.stderr)
        return False
    # no -Werror: a user's compiler may warn where ours does not (tests/test_native_host.py uses it)
    command = [compiler, "-shared", "-fPIC", "-pthread", "-O2", "-Wall", f"-I{FMI2_HEADERS}",
               str(NATIVE_LOADER), "-o", str(output), "-ldl"]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        print(f"build_fmu: compiling the native loader failed, so the FMUs run in Python hosts only:\n"
              f"{' '.join(command)}\n{result.stderr}", file=sys.stderr)
        return False
    return True


def add_native_loader(fmu: Path, fmu_name: str) -> None:
    """Make ``fmu``'s linux64 binary load in a native host (see the module docstring); unchanged if it cannot."""
    python = recorded_python()
    if python is None:
        return
    binary = f"{LINUX_BINARIES}/{fmu_name}.so"
    with tempfile.TemporaryDirectory(prefix="stiffspring_loader_") as tmp:
        loader = Path(tmp) / "loader.so"
        if not compile_native_loader(loader):
            return
        rewritten = Path(tmp) / fmu.name
        with zipfile.ZipFile(fmu) as source, zipfile.ZipFile(rewritten, "w", zipfile.ZIP_DEFLATED) as target:
            for item in source.infolist():
                data = source.read(item)
                if item.filename == binary:
                    target.writestr(f"{LINUX_BINARIES}/{fmu_name}{REAL_LIBRARY_SUFFIX}", data)
                elif item.filename != PYTHON_CONFIG:
                    target.writestr(item, data)
            if binary not in source.namelist():
                raise SystemExit(f"build_fmu: {fmu} has no {binary}")
            target.write(loader, binary)
            target.writestr(PYTHON_CONFIG, "".join(f"{key}={value}\n" for key, value in python.items()))
        shutil.move(rewritten, fmu)


def build_ssp(ssp_name: str, dest: Path) -> Path:
    """Pack ``pipelines/<ssd>`` with the already built FMUs from ``dest`` into ``dest/<name>.ssp``."""
    ssd, fmus = SSPS[ssp_name]
    target = dest / f"{ssp_name}.ssp"
    with zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.write(DATA / "pipelines" / ssd, "SystemStructure.ssd")
        for fmu in fmus:
            archive.write(dest / f"{fmu}.fmu", f"resources/{fmu}.fmu")
    return target


#: What ``--help`` says the command does (plain text: the module docstring's first line is reST).
DESCRIPTION = ("Build stiffspring's FMUs (and the SSPs of the dragged particle and the tethered load, once their "
               "FMUs are in the folder), or export a scene file with ports as its own FMU (--scene FILE --name NAME).")


def main(argv=None, prog=None) -> int:
    parser = argparse.ArgumentParser(prog=prog, description=DESCRIPTION)
    parser.add_argument("--out", metavar="DIR", type=Path, default=fmu_folder(),
                        help=f"output folder (default: {fmu_folder()}; $STIFFSPRING_FMU_DIR sets it)")
    # the name build_fmu.py had first, still accepted; left out of the help, which names one option
    parser.add_argument("--dest", dest="out", type=Path, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    parser.add_argument("fmus", nargs="*", default=[*FMUS, *SCENES], metavar="FMU",
                        help=f"FMUs to build (default: all, {', '.join([*FMUS, *SCENES])})")
    parser.add_argument("--scene", metavar="FILE", type=Path,
                        help="export this scene file, with its ports (docs/ports.md), as its own FMU "
                             "instead (with --name)")
    parser.add_argument("--name", metavar="NAME", help="the exported scene's FMU name (with --scene): NAME.fmu")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.scene is not None or args.name is not None:
        if args.scene is None or args.name is None or args.fmus != [*FMUS, *SCENES]:
            parser.error("--scene FILE and --name NAME go together, without FMU names")
        print(f"built {build_scene(args.scene, args.name, args.out)}")
        print(f"wrote {args.out / (args.name + OSP_SUFFIX)}")
        return 0
    for name in args.fmus:
        if name in FMUS:
            print(f"built {build(name, args.out)}")
        elif name in SCENES:
            print(f"built {build_scene(DATA / 'pipelines' / SCENES[name], name, args.out)}")
        else:
            parser.error(f"unknown FMU {name!r}; known: {', '.join([*FMUS, *SCENES])}")
    for name, (_, needed) in SSPS.items():
        if all((args.out / f"{fmu}.fmu").exists() for fmu in needed):
            print(f"built {build_ssp(name, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
