"""Generate the official Kinova Mico (m1n6s200) URDF from the description in ``rtb-data``.

``rtb-data==1.1.0`` ships Kinova's ``kinova_description`` (xacro files and meshes). It is copied
into a cache directory, every ``$(find kinova_description)`` is replaced with that directory (xacro
would otherwise ask ROS for the package), and ``m1n6s200_standalone.xacro`` is expanded with the
``xacro`` package. Mesh paths stay ``package://kinova_description/...``; :func:`resolve_package_uri`
maps them into the cache. Nothing generated is committed to the repository.
"""

from __future__ import annotations

import os
import shutil
from importlib import resources
from pathlib import Path

ROBOT_NAME = "m1n6s200"
PACKAGE_NAME = "kinova_description"
_FIND_TOKEN = f"$(find {PACKAGE_NAME})"
_GENERATOR_VERSION = "1"


def cache_dir() -> Path:
    """The cache directory: $ORCHARD_SERVO_CACHE, else $XDG_CACHE_HOME/orchard-servo."""
    explicit = os.environ.get("ORCHARD_SERVO_CACHE")
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "orchard-servo"


def description_dir() -> Path:
    """Where the copied ``kinova_description`` package lives in the cache."""
    return cache_dir() / "description" / PACKAGE_NAME


def _source_description() -> Path:
    try:
        root = resources.files("rtbdata") / "xacro" / PACKAGE_NAME
    except ModuleNotFoundError as error:
        raise RuntimeError(
            "the Kinova description needs the PyPI package rtb-data==1.1.0 (pip install -e .)"
        ) from error
    path = Path(str(root))
    if not (path / "urdf" / f"{ROBOT_NAME}_standalone.xacro").is_file():
        raise RuntimeError(
            f"rtb-data has no {ROBOT_NAME} description at {path}: pin rtb-data 1.1.0"
        )
    return path


def _copy_description(target: Path) -> None:
    source = _source_description()
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(source / "meshes", target / "meshes", ignore=shutil.ignore_patterns("*.SLDPRT"))
    (target / "urdf").mkdir(parents=True)
    for xacro_file in (source / "urdf").iterdir():
        text = xacro_file.read_text()
        (target / "urdf" / xacro_file.name).write_text(text.replace(_FIND_TOKEN, str(target)))


def _expand_xacro(standalone: Path) -> str:
    import xacro

    try:
        document = xacro.process_file(str(standalone))
    except Exception as error:  # xacro raises its own and XML parser errors
        raise RuntimeError(f"xacro failed on {standalone}: {error}") from error
    return document.toprettyxml(indent="  ")


def urdf_path(regenerate: bool = False) -> Path:
    """Path of the generated URDF, generating it (and the mesh copy) on first use."""
    urdf = cache_dir() / "description" / f"{ROBOT_NAME}.v{_GENERATOR_VERSION}.urdf"
    if urdf.is_file() and not regenerate:
        return urdf
    target = description_dir()
    _copy_description(target)
    xml = _expand_xacro(target / "urdf" / f"{ROBOT_NAME}_standalone.xacro")
    urdf.parent.mkdir(parents=True, exist_ok=True)
    partial = urdf.with_suffix(".tmp")
    partial.write_text(xml)
    partial.replace(urdf)
    return urdf


def urdf_xml() -> str:
    """The generated URDF as text."""
    return urdf_path().read_text()


def resolve_package_uri(uri: str) -> str:
    """Map ``package://kinova_description/...`` (as in the URDF) to a file in the cache."""
    prefix = f"package://{PACKAGE_NAME}/"
    if uri.startswith(prefix):
        return str(description_dir() / uri[len(prefix) :])
    return uri


def load_display_model():
    """The Mico as a ``yourdfpy.URDF`` with its meshes, for the 3-D view (viser)."""
    import yourdfpy

    return yourdfpy.URDF.load(
        str(urdf_path()),
        filename_handler=lambda fname: resolve_package_uri(fname),
        load_meshes=True,
        build_scene_graph=True,
    )
