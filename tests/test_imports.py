"""The shape of the house, read from the source: no import circle among eventvla's modules, and lerobot's
moving parts only behind the adapters (the layer contracts themselves: `lint-imports`, pyproject.toml).

Every import counts, also those inside functions (a lazy import is still a dependency)."""

import ast
from pathlib import Path

import eventvla

ROOT = Path(eventvla.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules: set[str], typing_too: bool = False) -> set[str]:
    """Modules (eventvla's, and external dotted names) that ``path`` imports anywhere in its body
    (function-level imports included, ``if TYPE_CHECKING:`` blocks only with ``typing_too``)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    tree = ast.parse(path.read_text(), str(path))
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
                   for stmt in block.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in typing_only and not typing_too:  # `if TYPE_CHECKING:` imports are for annotations, not run
            continue
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            out.add(base)
            out.update(f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in modules)
    return out


def _graph(typing_too: bool = False) -> dict[str, set[str]]:
    files = {_module_name(p): p for p in ROOT.rglob("*.py")}
    modules = set(files)
    return {name: _imports(path, modules, typing_too) for name, path in files.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_eventvla_modules():
    graph = _graph()
    # a package's __init__ re-exporting its modules is not a circle with them
    graph = {m: {i for i in deps if not m.startswith(i + ".")} for m, deps in graph.items()}
    assert len(graph) > 50 and "eventvla.sim.trials" in graph["eventvla.sim.replay"]
    assert _cycles(graph) == []


def test_the_sim_world_and_its_perturbation_protocols_do_not_import_each_other():
    """Not even for annotations: the protocols see the world through a Protocol of their own
    (``eventvla.sim.protocol.PerturbedScene``), so the world's module is the only one that knows both."""
    graph = _graph(typing_too=True)
    assert "eventvla.sim.protocol" in graph["eventvla.sim.world"]
    assert not any(d.startswith("eventvla.sim.world") for d in graph["eventvla.sim.protocol"])
    sim = {m: {d for d in deps if d.startswith("eventvla.sim.")} for m, deps in graph.items() if m.startswith("eventvla.sim.")}
    assert _cycles(sim) == []


def _importers_of(prefix: str) -> set[str]:
    return {m for m, deps in _graph().items() if any(d == prefix or d.startswith(prefix + ".") for d in deps)}


def test_lerobot_policies_and_peft_only_in_the_policy_adapter():
    """The adapter is a package cut along its seams; nothing outside it imports its parts."""
    adapter = "eventvla.policy.adapter"
    importers = _importers_of("lerobot.policies") | _importers_of("peft")
    assert adapter in importers and {m.rpartition(".")[0] or m for m in importers - {adapter}} == {adapter}
    parts = {m for m in _graph() if m.startswith(adapter + ".")}
    assert len(parts) >= 5 and not {m for m in _graph() if not m.startswith(adapter)} & _importers_of_any(parts)


def _importers_of_any(modules: set[str]) -> set[str]:
    return {m for m, deps in _graph().items() if deps & modules}


def test_lerobot_datasets_only_in_the_dataset_adapter():
    assert _importers_of("lerobot.datasets") <= {"eventvla.lerobot_datasets"} | {
        m for m in _graph() if m.startswith("eventvla.ingest")}
    assert "eventvla.lerobot_datasets" in _importers_of("lerobot.datasets")


def test_the_dataset_keys_are_lerobots():
    from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

    from eventvla import keys

    assert (keys.STATE, keys.ACTION, keys.IMAGE_PREFIX) == (OBS_STATE, ACTION, OBS_IMAGES + ".")
    assert keys.image_key("front") == "observation.images.front" == keys.image_key("observation.images.front")
    assert keys.camera_name("observation.images.wrist") == "wrist" == keys.camera_name("wrist")
