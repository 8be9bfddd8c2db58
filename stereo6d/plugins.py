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
import functools
import hashlib
import importlib
import importlib.metadata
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
    """What a method's results depend on, beyond its gain and options.

    Returns
    -------
    dict
        ``kind``, ``factory`` (``"module:function"``), ``modules`` (module name -> the first 16 hex
        digits of the SHA-256 of its file, for every module of :func:`own_modules` of the factory's
        module and of the module that defines the factory, if another), ``source_sha256`` (one
        SHA-256 of those files: an edit in any of them changes it) and, for an installed entry
        point, ``distribution`` (``"name version"`` of the package that registers it).

    Raises
    ------
    ConfigError
        The name does not resolve (:func:`load_factory`)."""
    kind = method_kind(name, builtin)
    factory = load_factory(name, builtin)
    target = {"built-in": lambda: builtin[name], "module:function": lambda: name,
              "entry point": lambda: installed_methods()[name]}[kind]()
    modules = own_modules([target.partition(":")[0], getattr(factory, "__module__", None) or ""])
    digest = hashlib.sha256()
    for path in sorted(set(modules.values())):
        digest.update(path.read_bytes())
    identity = {"kind": kind, "factory": target, "source_sha256": digest.hexdigest()[:16],
                "modules": {m: hashlib.sha256(path.read_bytes()).hexdigest()[:16] for m, path in sorted(modules.items())}}
    if kind == "entry point":
        ep = next(ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == name)
        identity["distribution"] = f"{ep.dist.name} {ep.dist.version}" if ep.dist is not None else ""
    return identity


def own_modules(roots: Sequence[str]) -> dict[str, Path]:
    """The files a method's code is made of: module name -> file, for the modules ``roots`` (and
    their parent packages) and every module they import, transitively, that is the researcher's own.

    Imports are read from the source (every ``import`` and ``from ... import`` statement, those
    inside functions too; relative ones resolved), found on :data:`sys.path` without importing
    anything. A module is the researcher's own unless it is built in, in the standard library, in
    an installation directory (``site-packages``: an installed distribution, whose version stands
    for its files) or part of the stereo6d distribution (the platform every method runs on); a
    package installed in editable mode (``pip install -e``) lives in its source tree and is
    followed. The roots themselves are always kept. Not seen: modules imported by a computed name
    (``importlib.import_module(name)``) and files read as data.
    """
    kept = {root for root in roots if root}
    found: dict[str, Path] = {}
    todo = [name for root in kept for name in _with_parents(root)]
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        spec = _find_spec(name)
        path = Path(spec.origin) if spec is not None and spec.has_location and spec.origin else None
        if path is None or not path.is_file() or not (name in kept or _is_own(name, path)):
            continue
        found[name] = path
        if path.suffix == ".py":
            package = name if spec.submodule_search_locations is not None else name.rpartition(".")[0]
            todo += [n for n in _imported_names(path, package) if n not in seen]
    return found


def _with_parents(name: str) -> list[str]:
    """``a.b.c`` -> ``a``, ``a.b``, ``a.b.c``: importing a module runs its packages' ``__init__``."""
    parts = name.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts) + 1)]


def _find_spec(name: str) -> Any:
    """The spec of module ``name`` (None when there is none), without importing it or its packages."""
    module = sys.modules.get(name)
    if module is not None:
        return getattr(module, "__spec__", None)
    from importlib.machinery import PathFinder

    spec, parts = None, name.split(".")
    for k in range(len(parts)):
        locations = None if k == 0 else spec.submodule_search_locations
        if k and locations is None:  # an attribute of a module, not a submodule
            return None
        spec = PathFinder.find_spec(".".join(parts[: k + 1]), None if locations is None else list(locations))
        if spec is None:
            return None
    return spec


def _imported_names(path: Path, package: str) -> list[str]:
    """The modules a source file may import (module docstring of :func:`own_modules`): every name of
    its import statements with the packages above it, and ``pkg.name`` for ``from pkg import name``
    (a submodule, or else nothing to find)."""
    import ast

    try:
        tree = ast.parse(path.read_bytes(), str(path))
    except (SyntaxError, ValueError):  # not this check's to judge: the import itself reports it
        return []
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [n for alias in node.names for n in _with_parents(alias.name)]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".") if package else []
                up = parts[: len(parts) - (node.level - 1)] if node.level > 1 else parts
                base = ".".join([*up, *([node.module] if node.module else [])])
            if base:
                names += _with_parents(base) + [f"{base}.{alias.name}" for alias in node.names if alias.name != "*"]
    return names


def _is_own(name: str, path: Path) -> bool:
    """Whether module ``name`` at ``path`` is the researcher's own (:func:`own_modules`)."""
    if name.partition(".")[0] in _platform_packages():
        return False
    resolved = path.resolve()
    return not any(resolved.is_relative_to(d) for d in _installation_dirs())


@functools.cache
def _installation_dirs() -> tuple[Path, ...]:
    """The standard library's and the installed distributions' folders."""
    import site
    import sysconfig

    paths = sysconfig.get_paths()
    dirs = [paths[k] for k in ("stdlib", "platstdlib", "purelib", "platlib") if k in paths]
    dirs += [*site.getsitepackages(), site.getusersitepackages()]
    return tuple(Path(d).resolve() for d in dirs if d)


@functools.cache
def _platform_packages() -> frozenset[str]:
    """The top-level packages of the stereo6d distribution (``stereo6d``, ``sim``, ...)."""
    top = __name__.partition(".")[0]
    try:
        listed = (importlib.metadata.distribution(top).read_text("top_level.txt") or "").split()
    except importlib.metadata.PackageNotFoundError:  # run from a source tree, not installed
        listed = []
    return frozenset({top, *listed})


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
