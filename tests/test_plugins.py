"""Tests of stereo6d.plugins: methods named ``package.module:function`` or registered as entry
points, through the trial runner, the study schema and the command line."""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

import pytest

from stereo6d import plugins, schema
from stereo6d.cli import main
from stereo6d.errors import ConfigError
from stereo6d.trials import METHODS, corke_ibvs_example, parse_trial_set, run_trial, save_trial_set

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "stereo6d-points-dls"


def register_example(monkeypatch, tmp_path: Path, name: str = "points-dls") -> None:
    """Put the example plugin on ``sys.path`` and register it under the ``stereo6d.methods`` entry
    points as an installed distribution would: a ``.dist-info`` with ``entry_points.txt`` on the
    path (what ``pip install`` writes), read by the real :mod:`importlib.metadata` lookup."""
    site = tmp_path / "site"
    info = site / "stereo6d_points_dls-0.1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: stereo6d-points-dls\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text(f"[stereo6d.methods]\n{name} = stereo6d_points_dls:make_controller\n")
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.syspath_prepend(str(site))


def stereo_trial_set(gain: float = 3.0):
    from test_ibvs import stereo_set

    d = stereo_set()
    d["controller"].update(gain=gain, dt=0.01, feature_tolerance_px=0.005, max_steps=3000)
    return parse_trial_set(d)


@pytest.fixture
def user_module(monkeypatch, tmp_path):
    """A module ``my_methods`` on the path with good and broken factories."""
    (tmp_path / "my_methods.py").write_text(textwrap.dedent("""
        from stereo6d.errors import ConfigError
        from stereo6d.plants import CommandKind
        from stereo6d.trials import make_pbvs

        NOT_CALLABLE = 3

        def pbvs_again(trial_set, trial, plant, options):
            return make_pbvs(trial_set, trial, plant, options)

        def raises(trial_set, trial, plant, options):
            raise ZeroDivisionError("no gain")

        def bad_option(trial_set, trial, plant, options):
            raise ConfigError("alpha: expected a number, found 'x'")

        def not_a_controller(trial_set, trial, plant, options):
            return object()

        class _Camera:
            command_kind = CommandKind.CAMERA_TWIST
            def initial_state(self, obs, joints): return None
            def step(self, state, obs, joints, t, dt): raise AssertionError

        def wrong_kind(trial_set, trial, plant, options):
            return _Camera()
    """))
    (tmp_path / "broken_import.py").write_text("import no_such_dependency_xyz\n")
    (tmp_path / "syntax_error.py").write_text("def f(:\n")
    monkeypatch.syspath_prepend(str(tmp_path))


def test_module_function_runs_like_the_builtin(user_module):
    ts = stereo_trial_set(gain=0.03)
    mine, builtin = run_trial(ts, 0, "my_methods:pbvs_again"), run_trial(ts, 0, "pbvs")
    assert mine.row["status"] == "converged" and mine.row["success"]
    assert mine.row == builtin.row


@pytest.mark.parametrize(
    "method, message",
    [
        ("nonexistent", r"method 'nonexistent' is unknown: expected a built-in method \['2.5d', '6d', .*'package.module:function'"),
        ("no_such_pkg.mod:f", r"method 'no_such_pkg.mod:f': module 'no_such_pkg.mod' not found"),
        ("my_methods.sub:f", r"module 'my_methods.sub' not found"),
        ("broken_import:f", r"importing 'broken_import' failed: No module named 'no_such_dependency_xyz'"),
        ("syntax_error:f", r"importing 'syntax_error' raised SyntaxError"),
        ("my_methods:absent", r"module 'my_methods' has no attribute 'absent'"),
        ("my_methods:NOT_CALLABLE", r"expected 'my_methods:NOT_CALLABLE' to be a callable factory, found a int"),
        ("my_methods:", r"expected 'package.module:function', found 'my_methods:'"),
        ("my_methods:raises", r"method 'my_methods:raises': the factory raised ZeroDivisionError: no gain"),
        ("my_methods:bad_option", r"method 'my_methods:bad_option': alpha: expected a number, found 'x'"),
        ("my_methods:not_a_controller", r"expected a Controller \(command_kind, initial_state, step\), found a object without initial_state, step, command_kind"),
        ("my_methods:wrong_kind", r"expected command_kind 'ee_twist' \(what the plant takes\), found 'camera_twist'"),
    ],
)
def test_broken_methods_are_refused_by_name(user_module, method, message):
    with pytest.raises(ConfigError, match=message):
        run_trial(stereo_trial_set(), 0, method)


def test_entry_point_is_found_and_runs(monkeypatch, tmp_path):
    assert "points-dls" not in plugins.installed_methods()
    register_example(monkeypatch, tmp_path)
    assert plugins.installed_methods()["points-dls"] == "stereo6d_points_dls:make_controller"
    assert plugins.method_kind("points-dls", METHODS) == "entry point"
    outcome = run_trial(stereo_trial_set(), 0, "points-dls")
    assert outcome.row["status"] == "converged" and outcome.row["success"], outcome.row
    # the factory refuses the setup it is not defined for, by name
    with pytest.raises(ConfigError, match="method 'points-dls': setup: expected 'eye_to_hand_stereo'"):
        run_trial(corke_ibvs_example(), 0, "points-dls")


def test_builtin_names_win_over_entry_points(monkeypatch, tmp_path):
    register_example(monkeypatch, tmp_path, name="pbvs")
    assert plugins.method_kind("pbvs", METHODS) == "built-in"
    ts = stereo_trial_set(gain=0.03)
    assert plugins.load_factory("pbvs", METHODS).__name__ == "make_pbvs"
    assert run_trial(ts, 0, "pbvs").row["steps"] > 0


def test_study_schema_resolves_method_names(user_module):
    check = schema.METHOD
    assert schema.validate("6d", check, "methods.a.method") == "6d"
    assert schema.validate("my_methods:pbvs_again", check, "methods.a.method") == "my_methods:pbvs_again"
    with pytest.raises(ConfigError, match=r"methods.a.method: method 'my_methods:absent': module 'my_methods' has no attribute"):
        schema.validate("my_methods:absent", check, "methods.a.method")
    with pytest.raises(ConfigError, match=r"methods.a.method: method 'sixd' is unknown"):
        schema.validate("sixd", check, "methods.a.method")


def test_e2_config_takes_an_external_method(user_module, tmp_path):
    import numpy as np

    from experiments import config_path
    from experiments.monte_carlo import mc_trial, mc_trials
    from stereo6d.experiment import load_config, parse_assignment, validate

    text = config_path("e2_monte_carlo").read_text()
    line = 'pbvs = { method = "pbvs", gain = 0.06 }\n'
    assert line in text
    (tmp_path / "e2.toml").write_text(text.replace(line, line + 'mine = { method = "my_methods:pbvs_again", gain = 0.06 }\n'))
    config = load_config(tmp_path / "e2.toml", quick=True, overrides=[parse_assignment("trials.n_trials=1")])
    config["methods"] = {k: config["methods"][k] for k in ("pbvs", "mine")}
    trial = mc_trials(config, np.random.default_rng(0))[0]
    rows = mc_trial(config, trial, np.random.default_rng(0))["methods"]
    assert rows["mine"] == rows["pbvs"]
    with pytest.raises(ConfigError, match="methods.pbvs.method: method 'my_methods:absent'"):
        validate(load_config(config_path("e2_monte_carlo"), quick=True, overrides=[parse_assignment('methods.pbvs.method="my_methods:absent"')]))


def test_cli_trials_run_names_the_broken_factory(user_module, tmp_path, capsys):
    save_trial_set(tmp_path / "t.json", corke_ibvs_example())
    for method, message in (("my_methods:absent", "has no attribute 'absent'"), ("my_methods:raises", "ZeroDivisionError"),
                            ("nonexistent", "is unknown")):
        code = main(["trials", "run", "--method", method, "--trials", str(tmp_path / "t.json"), "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert code == 2 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


def test_cli_trials_run_an_entry_point(monkeypatch, tmp_path, capsys):
    register_example(monkeypatch, tmp_path)
    ts = stereo_trial_set()
    save_trial_set(tmp_path / "t.json", ts)
    assert main(["trials", "run", "--method", "points-dls", "--trials", str(tmp_path / "t.json"), "--out", str(tmp_path / "o"),
                 "--option", "damping=0.02"]) == 0
    assert json.loads(capsys.readouterr().out)["success_rate"] == 1.0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["options"] == {"damping": 0.02}
    assert main(["trials", "run", "--method", "points-dls", "--trials", str(tmp_path / "t.json"), "--out", str(tmp_path / "o2"),
                 "--option", "damping=-1"]) == 2
    assert "method 'points-dls': damping: expected >= 0, found -1.0" in capsys.readouterr().err


def test_readme_factory_runs_by_module_function(monkeypatch, tmp_path):
    """The factory README shows ("Benchmark your controller") is real: written to a module, named
    ``module:function``, it servos a pure translation to the goal."""
    import re

    import numpy as np

    from stereo6d import se3
    from test_ibvs import stereo_set

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## Benchmark your controller"):]
    (tmp_path / "readme_factory.py").write_text(re.search(r"```python\n(.*?)```", section, re.S).group(1))
    monkeypatch.syspath_prepend(str(tmp_path))
    d = stereo_set()
    T_d = np.asarray(d["trials"][0]["T_b_ee_desired"])
    d["trials"][0]["T_b_ee_initial"] = (se3.make_T(np.eye(3), [0.05, -0.04, 0.03]) @ T_d).tolist()
    d["controller"].update(gain=3.0, dt=0.01, feature_tolerance_px=0.005, max_steps=2000)
    outcome = run_trial(parse_trial_set(d), 0, "readme_factory:make_controller")
    assert outcome.row["status"] == "converged" and outcome.row["success"], outcome.row


def test_a_module_in_the_current_folder_is_found_as_python_m_would(monkeypatch, tmp_path):
    import sys

    folder = tmp_path / "here"
    folder.mkdir()
    (folder / "cwdmod.py").write_text("from stereo6d.trials import make_pbvs as make_controller\n")
    monkeypatch.setattr(sys, "path", list(sys.path))
    monkeypatch.chdir(folder)
    assert plugins.load_factory("cwdmod:make_controller", METHODS).__name__ == "make_pbvs"
    assert str(folder) in sys.path  # so that spawned workers find it too
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"module 'elsewhere' not found, neither on the Python path nor in the current folder "
                                          r".*add that folder to PYTHONPATH"):
        plugins.load_factory("elsewhere:make_controller", METHODS)


@pytest.mark.parametrize("method, hint", [
    ("pbv", "did you mean 'pbvs'?"), ("PBVS", "did you mean 'pbvs'?"), ("6D", "did you mean '6d'"),
    ("my_servo.make_controller", "did you mean 'my_servo:make_controller'? a factory is named 'package.module:function'"),
    ("my_methods:pbvs_agian", "no attribute 'pbvs_agian' (did you mean 'pbvs_again'?)"),
])
def test_near_misses_get_a_suggestion(user_module, method, hint):
    with pytest.raises(ConfigError) as info:
        plugins.load_factory(method, METHODS)
    assert hint in str(info.value), str(info.value)


def test_an_option_without_a_value_names_the_option_flag(tmp_path, capsys):
    from stereo6d.cli import main

    save_trial_set(tmp_path / "t.json", corke_ibvs_example())
    for argv in (["benchmark", "--method", "6d", "--quick"], ["trials", "run", "--method", "ibvs", "--trials", str(tmp_path / "t.json")]):
        assert main([*argv, "--option", "rot_gain", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert "--option 'rot_gain': expected KEY=VALUE" in err and "--set" not in err, err


def test_own_modules_follow_the_researchers_files_and_stop_at_installed_ones(monkeypatch, tmp_path):
    """A factory's module, what it imports at the top and inside functions, through packages and
    relative imports, transitively; not the standard library, installed distributions or stereo6d."""
    files = {
        "servo_law.py": "import json\nimport numpy as np\nimport stereo6d.se3\nfrom servo_parts import gains\n"
                        "from servo_parts.filters import smooth\n\n"
                        "def make_controller(trial_set, trial, plant, options):\n    import servo_lazy\n",
        "servo_parts/__init__.py": "",
        "servo_parts/gains.py": "from . import limits\nfrom .limits import *\n",
        "servo_parts/limits.py": "from stereo6d.plants import CommandKind\nimport no_such_module_anywhere\n",
        "servo_parts/filters.py": "def smooth(x):\n    return x\n",
        "servo_lazy.py": "",
        "unrelated.py": "",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path))
    found = plugins.own_modules(["servo_law"])
    assert sorted(found) == ["servo_law", "servo_lazy", "servo_parts", "servo_parts.filters", "servo_parts.gains",
                             "servo_parts.limits"]
    assert found["servo_parts.limits"] == tmp_path / "servo_parts" / "limits.py"
    assert "servo_law" not in sys.modules  # found, not imported


def test_built_in_methods_are_keyed_by_their_own_module_only():
    # the platform's other modules are the platform (every method runs on it), not a method's identity
    assert set(plugins.method_identity("6d", METHODS)["modules"]) == {"stereo6d.control.sixd"}
