"""The package reads top-down: cli -> (sweep, diagnostics) -> trainer -> (hooks, online, video,
evaluate, loss, data, ...), and no module imports one at its own layer or above, at the top of
the file or inside a function."""
import ast
import pathlib

import torchrl_pql

LAYERS = [
    {"_compat", "checkpoints", "jacobian", "time_sampler", "networks", "update", "presets", "report", "data.common"},
    {"data.ogbench", "data.minari", "data.d4rl", "loss"},
    {"data", "data.generate", "config"},
    {"evaluate", "rundir"},
    {"video", "online"},
    {"hooks"},
    {"trainer"},
    {"diagnostics", "sweep"},
    {"study"},
    {"cli"},
    {"__main__"},
]
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}
ROOT = pathlib.Path(torchrl_pql.__file__).parent


def imports(path: pathlib.Path) -> set[str]:
    """The torchrl_pql modules a file imports, by their names under the package."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("torchrl_pql"):
            module = node.module.removeprefix("torchrl_pql").lstrip(".")
            if not module:  # from torchrl_pql import x: x is a module or a name of the package's top
                found.update(alias.name for alias in node.names if alias.name in LAYER)
            else:
                found.add(module)
        elif isinstance(node, ast.Import):
            found.update(a.name.removeprefix("torchrl_pql.") for a in node.names if a.name.startswith("torchrl_pql."))
    return found


def test_every_module_has_a_layer():
    modules = {str(p.relative_to(ROOT).with_suffix("")).replace("/", ".").removesuffix(".__init__")
               for p in ROOT.rglob("*.py")} - {"__init__"}
    assert modules == set(LAYER)


def test_no_module_imports_its_own_layer_or_above():
    upward = []
    for name, layer in LAYER.items():
        path = ROOT / (name.replace(".", "/") + ".py")
        if not path.exists():
            path = ROOT / name.replace(".", "/") / "__init__.py"
        for imported in imports(path):
            base = imported if imported in LAYER else imported.rsplit(".", 1)[0]
            if base != name and not base.startswith(name + ".") and LAYER[base] >= layer:
                upward.append(f"{name} imports {imported}")
    assert not upward
