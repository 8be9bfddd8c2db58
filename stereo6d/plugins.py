"""Controller methods from outside the package: how a method name resolves to its factory.

A method name is one of three things, tried in this order:

1. a built-in name, a key of :data:`stereo6d.trials.METHODS` (``ibvs``, ``pbvs``, ``6d``, ...);
2. ``package.module:function``, any importable factory (the module is imported on first use; a
   module in the current folder is found as ``python -m`` would find it);
3. the name of an entry point of the group :data:`ENTRY_POINT_GROUP` (``stereo6d.methods``)
   that an installed package declares, e.g. in its ``pyproject.toml``::

       [project.entry-points."stereo6d.methods"]
       points-dls = "stereo6d_example_dls:make_controller"

Whatever the name, the factory has the signature of :data:`stereo6d.trials.METHODS`'s factories::

    make_controller(trial_set, trial, plant, options) -> Controller

and the controller it returns follows :class:`stereo6d.runner.Controller` (``command_kind``,
``initial_state``, ``step``). A name that resolves to nothing, a module that fails to import, an
attribute that is missing or not callable, a factory that raises, or a controller of the wrong
command kind is refused with a :class:`~stereo6d.errors.ConfigError` naming the method and what
went wrong.
"""

from __future__ import annotations

import difflib
import hashlib
import importlib
import importlib.metadata
import inspect
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from stereo6d.errors import ConfigError, Stereo6dError

#: The entry-point group installed packages register controller factories under.
ENTRY_POINT_GROUP = "stereo6d.methods"


def installed_methods() -> dict[str, str]:
    """The methods installed packages register: entry-point name -> ``"module:function"``.

    Read from the installed distributions' metadata (:func:`importlib.metadata.entry_points`) at
    each call, so a package installed while the process runs is seen; nothing is imported."""
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def method_kind(name: str, builtin: Mapping[str, str]) -> str:
    """How ``name`` resolves: ``"built-in"``, ``"module:function"`` or ``"entry point"`` (see the
    module docstring); raises :class:`ConfigError` for a name that is none of them."""
    if name in builtin:
        return "built-in"
    if ":" in name:
        return "module:function"
    if name in installed_methods():
        return "entry point"
    raise _unknown(name, builtin)


def did_you_mean(name: str, candidates: Sequence[str]) -> str:
    """`` (did you mean 'x'?)`` for the candidates closest to ``name`` (:func:`difflib.get_close_matches`,
    case aside), else ``""``: the tail of an error message refusing a near-miss name."""
    by_lower = {c.lower(): c for c in candidates}
    if name.lower() in by_lower:
        close = [by_lower[name.lower()]]
    else:
        close = [by_lower[c] for c in difflib.get_close_matches(name.lower(), list(by_lower), n=2, cutoff=0.6)]
    return f" (did you mean {' or '.join(map(repr, close))}?)" if close else ""


def _unknown(name: str, builtin: Mapping[str, str]) -> ConfigError:
    installed = sorted(installed_methods())
    if "." in name and ":" not in name:  # 'my_servo.make_controller': the module and the function split by ':'
        module, _, function = name.rpartition(".")
        hint = f" (did you mean {module + ':' + function!r}? a factory is named 'package.module:function')"
    else:
        hint = did_you_mean(name, [*builtin, *installed])
    return ConfigError(
        f"method {name!r} is unknown{hint}: expected a built-in method {sorted(builtin)}, an installed {ENTRY_POINT_GROUP!r} "
        f"entry point {installed} or 'package.module:function'"
    )


def _import_module(module_name: str, method: str) -> Any:
    """Import the module of a ``module:function`` method. A module that is not on the Python path but
    in the current folder is imported from there, as ``python -m`` would (the folder is appended to
    :data:`sys.path`, so worker processes find it too); otherwise the message says how to make it
    importable."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        # the module itself, or something it imports
        missing = exc.name or ""
        if not (module_name == missing or module_name.startswith(missing + ".")):
            raise ConfigError(f"method {method!r}: importing {module_name!r} failed: {exc}") from None
    cwd = str(Path.cwd())
    top = module_name.split(".")[0]
    if cwd not in sys.path and ((Path(cwd) / f"{top}.py").is_file() or (Path(cwd) / top).is_dir()):
        sys.path.append(cwd)
        importlib.invalidate_caches()
        return _import_module(module_name, method)
    raise ConfigError(f"method {method!r}: module {module_name!r} not found, neither on the Python path nor in the current "
                      f"folder {cwd}: run from the folder that holds it, or add that folder to PYTHONPATH "
                      f"(PYTHONPATH=/path/to/folder stereo6d ...), or pip install its package")


def _import_target(target: str, method: str) -> Any:
    module_name, sep, attr = target.partition(":")
    if not (sep and module_name and attr) or ":" in attr:
        raise ConfigError(f"method {method!r}: expected 'package.module:function', found {target!r}")
    try:
        module = _import_module(module_name, method)
    except ConfigError:
        raise
    except Exception as exc:  # the user's module: any error while importing it is a bad method
        raise ConfigError(f"method {method!r}: importing {module_name!r} raised {type(exc).__name__}: {exc}") from None
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            names = [n for n in dir(obj) if not n.startswith("_") and callable(getattr(obj, n, None))]
            raise ConfigError(f"method {method!r}: module {module_name!r} has no attribute {attr!r}{did_you_mean(part, names)}")
        obj = getattr(obj, part)
    return obj


def load_factory(name: str, builtin: Mapping[str, str]) -> Callable[..., Any]:
    """The controller factory a method name resolves to (module docstring).

    Parameters
    ----------
    name : str
        A built-in name, ``"package.module:function"`` or an installed entry point's name.
    builtin : mapping of str to str
        The built-in registry (:data:`stereo6d.trials.METHODS`): name -> ``"module:function"``.

    Raises
    ------
    ConfigError
        An unknown name, a malformed ``module:function``, a module that is not found or fails to
        import, a missing attribute, an object that is not callable.
    """
    if not isinstance(name, str) or not name:
        raise ConfigError(f"method: expected a non-empty string, found {name!r}")
    kind = method_kind(name, builtin)
    target = {"built-in": lambda: builtin[name], "module:function": lambda: name,
              "entry point": lambda: installed_methods()[name]}[kind]()
    factory = _import_target(target, name)
    if not callable(factory):
        raise ConfigError(f"method {name!r}: expected {target!r} to be a callable factory, found a {type(factory).__name__}")
    return factory


def method_identity(name: str, builtin: Mapping[str, str]) -> dict:
    """What a method's results depend on, beyond its gain and options: ``kind``, ``factory``
    (``"module:function"``), ``source_sha256`` (SHA-256 of the source files of the factory's module
    and of the module that defines the factory, if another: an edit there changes it; an edit in a
    further module they import does not) and, for an installed entry point, ``distribution``
    (``"name version"`` of the package that registers it).

    Raises
    ------
    ConfigError
        The name does not resolve (:func:`load_factory`)."""
    kind = method_kind(name, builtin)
    factory = load_factory(name, builtin)
    target = {"built-in": lambda: builtin[name], "module:function": lambda: name,
              "entry point": lambda: installed_methods()[name]}[kind]()
    files = {getattr(sys.modules.get(target.partition(":")[0]), "__file__", None)}
    try:
        files.add(inspect.getsourcefile(factory))
    except TypeError:  # a callable without source (a builtin, a functools.partial): its module's file counts
        pass
    digest = hashlib.sha256()
    for path in sorted(f for f in files if f):
        digest.update(Path(path).read_bytes())
    identity = {"kind": kind, "factory": target, "source_sha256": digest.hexdigest()[:16]}
    if kind == "entry point":
        ep = next(ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == name)
        identity["distribution"] = f"{ep.dist.name} {ep.dist.version}" if ep.dist is not None else ""
    return identity


def call_factory(name: str, factory: Callable[..., Any], args: Sequence[Any], command_kind: Any, *, external: bool) -> Any:
    """Build a controller with ``factory(*args)`` and check it against the controller protocol.

    Parameters
    ----------
    name : str
        The method's name, for messages.
    factory : callable
        ``make_controller(trial_set, trial, plant, options)``.
    args : sequence
        ``(trial_set, trial, plant, options)``.
    command_kind : stereo6d.plants.CommandKind
        The plant's; the controller's must be the same.
    external : bool
        The factory is not the package's own: any exception it raises becomes a
        :class:`ConfigError` naming the method (a built-in factory's bug stays a bug).

    Raises
    ------
    ConfigError
        The factory raised (its own :class:`ConfigError` keeps its message, prefixed by the
        method), or the object it returned lacks ``command_kind``, ``initial_state`` or ``step``,
        or commands another kind than the plant takes.
    """
    try:
        controller = factory(*args)
    except Stereo6dError as exc:
        raise type(exc)(f"method {name!r}: {exc}") from None
    except Exception as exc:
        if not external:
            raise
        raise ConfigError(f"method {name!r}: the factory raised {type(exc).__name__}: {exc}") from None
    missing = [a for a in ("initial_state", "step") if not callable(getattr(controller, a, None))]
    if missing or not hasattr(controller, "command_kind"):
        missing += [] if hasattr(controller, "command_kind") else ["command_kind"]
        raise ConfigError(f"method {name!r}: expected a Controller (command_kind, initial_state, step), "
                          f"found a {type(controller).__name__} without {', '.join(missing)}")
    if controller.command_kind is not command_kind:
        found = getattr(controller.command_kind, "value", controller.command_kind)
        raise ConfigError(f"method {name!r}: expected command_kind {command_kind.value!r} (what the plant takes), found {found!r}")
    return controller


def check_method_name(builtin: Sequence[str]) -> Callable[[str, str], None]:
    """A schema check (:mod:`stereo6d.schema`) that a config's method name resolves to a factory;
    ``builtin`` are the built-in names (accepted without importing them)."""

    def check(value: str, key: str) -> None:
        if value in builtin:
            return
        try:
            load_factory(value, dict.fromkeys(builtin, ""))
        except ConfigError as exc:
            raise ConfigError(f"{key}: {exc}") from None

    return check
