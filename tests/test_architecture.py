"""docs/architecture.md's module graph is what the imports give (docs/module_graph.py)."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _module_graph():
    spec = importlib.util.spec_from_file_location("module_graph", ROOT / "docs" / "module_graph.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_architecture_page_is_what_the_imports_give():
    mg = _module_graph()
    text = mg.PAGE.read_text(encoding="utf-8")
    assert mg.page_with(text, mg.generated()) == text, "run python docs/module_graph.py"


def test_the_graph_reads_the_imports():
    graph = _module_graph().import_graph(ROOT)
    assert "stereo6d.se3" in graph["stereo6d.control.sixd"]
    assert "stereo6d.control.sliding_mode.surface" in graph["stereo6d.control.sliding_mode.torque"]
    assert "sim.plant" in graph["sim.scene"]
    # a lazy import inside a function counts
    assert "experiments" in graph["stereo6d.cli"]


def test_transitive_reduction_keeps_what_is_reachable_and_drops_implied_edges():
    reduce = _module_graph().transitive_reduction
    graph = {"a": {"b", "c", "d"}, "b": {"c"}, "c": {"d"}, "d": set(), "e": {"d"}}
    assert reduce(graph) == {"a": {"b"}, "b": {"c"}, "c": {"d"}, "d": set(), "e": {"d"}}
