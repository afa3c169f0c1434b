"""The package's layers import only downward (read from the source's import statements,
function-level imports included), config loads without JAX, and load_config runs none."""

import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Lowest first: each layer is a folder (a package) of fatjax, or the top-level tuning package. A
# module may import its own layer and the layers below it.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("utilities", ("fatjax.util",)),
    ("physics", ("fatjax.physics",)),
    ("controllers", ("fatjax.controllers",)),
    ("simulation", ("fatjax.sim",)),
    ("configuration", ("fatjax.config",)),
    ("runs", ("fatjax.runs",)),
    ("studies", ("fatjax.studies",)),
    ("command line", ("fatjax.cli", "fatjax.__main__")),
    ("applications: identification and tuning", ("fatjax.identify", "tuning")),
]
PACKAGE_INIT = ("fatjax",)  # lazy re-exports (fatjax/__init__.py): imports nothing at load


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(name: str) -> int:
    for i, (_, folders) in enumerate(LAYERS):
        if any(name == f or name.startswith(f + ".") for f in folders):
            return i
    raise AssertionError(f"{name}: not inside a layer folder (tests/test_layers.py LAYERS)")


def _imports(path: pathlib.Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m.split(".")[0] in ("fatjax", "tuning")}


def _graph() -> dict[str, set[str]]:
    files = [*ROOT.joinpath("fatjax").rglob("*.py"), *ROOT.joinpath("tuning").rglob("*.py")]
    names = {_module_name(f): f for f in files}
    return {n: {m for m in _imports(f) if m in names and m != n} - set(PACKAGE_INIT) for n, f in names.items()}


def test_every_module_sits_in_a_layer_folder():
    """Only the package's __init__ and __main__ sit directly in fatjax/; every other module is in
    one of the layer folders (a new folder must be placed in LAYERS)."""
    loose = sorted(p.name for p in ROOT.joinpath("fatjax").glob("*.py") if p.name not in ("__init__.py", "__main__.py"))
    assert not loose, f"modules outside a layer folder: {loose}"
    for folder in ROOT.joinpath("fatjax").iterdir():
        if folder.is_dir() and folder.joinpath("__init__.py").exists():
            _layer(f"fatjax.{folder.name}")  # raises if the folder is in no layer
    for name in _graph():
        if name not in PACKAGE_INIT:
            _layer(name)


def test_every_import_points_down():
    upward = []
    for mod, deps in _graph().items():
        if mod in PACKAGE_INIT:
            continue
        for dep in deps:
            if _layer(dep) > _layer(mod):
                upward.append(f"{mod} ({LAYERS[_layer(mod)][0]}) imports {dep} ({LAYERS[_layer(dep)][0]})")
    assert not upward, "\n".join(sorted(upward))


def test_registered_controllers_sit_in_the_controllers_layer():
    """The registry names its modules as strings (imported on first use): the import graph does
    not see them, so check them here."""
    from fatjax.controllers import registry

    for name, module in registry.REGISTRY.items():
        assert _layer(module) == _layer("fatjax.controllers"), (name, module)


def test_no_import_cycles_between_modules():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(n, path):
        state[n] = 1
        for d in graph.get(n, ()):
            if d.startswith(n + "."):  # a package importing its own submodules
                continue
            if state.get(d) == 1 and not n.startswith(d + "."):
                raise AssertionError("import cycle: " + " -> ".join([*path, n, d]))
            if d not in state:
                visit(d, [*path, n])
        state[n] = 2

    for n in graph:
        if n not in state:
            visit(n, [])


def test_config_loads_without_jax_and_load_config_runs_none():
    """`import fatjax.config` imports no JAX; load_config validates a config with JAX unable to
    start any backend (JAX_PLATFORMS names none that exists), so it runs no JAX computation."""
    code = (
        "import sys\nimport fatjax.config as c\nassert 'jax' not in sys.modules, 'jax imported'\n"
        "cfg = c.load_config('configs/circle_payload.toml', {'controller.kind': 'nominal'})\n"
        "c.load_config('configs/square.toml'); c.load_config('configs/circle_3link.toml')\n"
        "print(cfg['controller']['kind'])\n"
    )
    env = {"JAX_PLATFORMS": "no_such_platform", "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "nominal"
