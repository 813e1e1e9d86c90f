"""The package's layers hold: every import in ``gateway/`` (at the top of a module or inside a
function) points down the data flow or sideways within its own package, never up.

Layers, lowest first (a module may import its own package and any lower layer):

    0  errors, fileio, diskquota, progress, auth   plain utilities
    1  skeleton                              the model every stage shares
    2  formats, metrics                      file syntax; RMSE over forward kinematics
    3  stream | compress | gait | board | sources
                                             the stages, independent of each other
    4  config                                TOML → settings of the stages
    5  daemon, outputs                       the services wiring stages from config; their
                                             outputs (MQTT)
    6  commands | testing                    the command line; fixtures and harness
    7  cli
    8  __main__

The packages of layers 3 and 6 are peers: none imports another (a source hands frames on, it never
opens the board; the daemon builds the board's pieces and passes them in).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "gateway"

LAYERS: dict[str, int] = {
    "gateway": 0, "errors": 0, "fileio": 0, "progress": 0, "auth": 0, "diskquota": 0,
    "skeleton": 1,
    "formats": 2, "metrics": 2,
    "stream": 3, "compress": 3, "gait": 3, "board": 3, "sources": 3,
    "config": 4,
    "daemon": 5, "outputs": 5,
    "commands": 6, "testing": 6,
    "cli": 7, "__main__": 8,
}
#: Layers whose packages are peers that must not import one another.
INDEPENDENT = {3, 6}

#: Known edges still to remove, each with the reason it is tolerated today (none left: the
#: DepthAI source gets the mount's accelerometer from the daemon, which builds it from [board]).
ALLOWED: set[tuple[str, str]] = set()


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, module: str) -> set[str]:
    """Every ``gateway...`` module ``path`` imports, relative imports resolved."""
    is_package = path.name == "__init__.py"
    package = module.split(".") if is_package else module.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            # ``from gateway import config`` / ``from . import x``: the names may be modules
            found.update(f"{target}.{alias.name}" for alias in node.names)
    return {name for name in found if name.split(".")[0] == "gateway"}


def unit(module: str) -> str:
    """The layer unit of a module: ``gateway.stream.packet`` → ``stream``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "gateway"


def violations(root: Path, layers: dict[str, int] = LAYERS,
               allowed: set[tuple[str, str]] = frozenset()) -> list[str]:
    """``importer -> imported: why`` for every import that breaks the layers."""
    found = []
    known = {module_name(p, root) for p in root.rglob("*.py")}
    for path in sorted(root.rglob("*.py")):
        module = module_name(path, root)
        source = unit(module)
        if source not in layers:
            found.append(f"{module}: package {source!r} has no layer (add it to LAYERS)")
            continue
        for target in sorted(imported_modules(path, module)):
            if target not in known and target.rpartition(".")[0] in known:
                continue  # a name imported from a module, not a module
            dest = unit(target)
            if dest == source or (module, target) in allowed:
                continue
            if dest not in layers:
                found.append(f"{module} -> {target}: package {dest!r} has no layer")
            elif layers[dest] > layers[source]:
                found.append(f"{module} -> {target}: up from layer {layers[source]} "
                             f"({source}) to {layers[dest]} ({dest})")
            elif layers[dest] == layers[source] and layers[source] in INDEPENDENT:
                found.append(f"{module} -> {target}: across layer {layers[source]} "
                             f"({source} and {dest} are peers)")
    return found


def test_no_module_imports_up_or_across_a_layer():
    assert violations(PACKAGE, allowed=ALLOWED) == []


def test_every_allowed_exception_still_exists():
    """An allow-listed edge that is gone must leave the list (else it would hide its return)."""
    still = {(m, t) for m, t in ALLOWED
             if t in imported_modules(PACKAGE.joinpath(*m.split(".")[1:]).with_suffix(".py"),
                                      m)}
    assert still == ALLOWED


def write(root: Path, relative: str, text: str = "") -> None:
    path = root / relative
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_the_checker_finds_every_kind_of_violation(tmp_path):
    root = tmp_path / "gateway"
    for relative in ("__init__.py", "errors.py", "config.py", "skeleton/__init__.py",
                     "skeleton/model.py", "sources/__init__.py", "board/__init__.py",
                     "board/gpio.py", "stream/__init__.py", "daemon/__init__.py"):
        write(root, relative)
    # allowed: down a layer, within a package (absolute and relative), a name from a module
    write(root, "stream/packet.py", "from gateway.errors import GatewayError\n"
                                    "from gateway.skeleton.model import Skeleton\n"
                                    "from . import encoder\nfrom .encoder import push\n")
    write(root, "stream/encoder.py", "def push(): pass\n")
    write(root, "daemon/gateway.py", "import gateway.config\nfrom gateway import stream\n")
    assert violations(root) == []

    write(root, "stream/transport.py", "from gateway.config import parse_address\n")
    write(root, "skeleton/synth.py", "def f():\n    from ..sources import keypoints\n")
    write(root, "sources/depthai.py", "from gateway import board\n")
    write(root, "compress/codec.py", "import gateway.daemon.gateway\n")
    write(root, "compress/__init__.py")
    write(root, "newpkg/thing.py", "")
    found = violations(root)
    assert found == [
        "gateway.compress.codec -> gateway.daemon.gateway: up from layer 3 (compress) to 5 "
        "(daemon)",
        "gateway.newpkg.thing: package 'newpkg' has no layer (add it to LAYERS)",
        "gateway.skeleton.synth -> gateway.sources: up from layer 1 (skeleton) to 3 "
        "(sources)",
        "gateway.sources.depthai -> gateway.board: across layer 3 (sources and board are peers)",
        "gateway.stream.transport -> gateway.config: up from layer 3 (stream) to 4 (config)",
    ]
    allowed = {("gateway.sources.depthai", "gateway.board")}
    assert len(violations(root, allowed=allowed)) == len(found) - 1
