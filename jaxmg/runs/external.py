"""A controller from outside the project, named on a command line: a third-party learner's policy scored on
the project's families beside the trained runs and the baselines.

``SPEC`` is ``MODULE:FACTORY`` (an importable module) or ``PATH.py:FACTORY`` (a file). ``FACTORY(env,
params)`` returns a plain function ``act(observations) -> corrections``, from every agent's observation
``(n_agents, observation_size)`` to ``(n_agents,)`` in [-1, 1], traceable by ``jit``; it sees the same
observations as the trained agents (:mod:`jaxmg.env.environment`), and the project wraps it with
:func:`jaxmg.env.controllers.plain_policy`.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

import jax

from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.errors import UsageError


def check_spec(spec: str, flag: str) -> tuple[str, str]:
    """``spec`` split into its module (or file) and factory name; a malformed one is refused in one line."""
    where, _, name = spec.rpartition(":")
    if not where or not name.isidentifier():
        raise UsageError(f"{flag} {spec}: expected MODULE:FACTORY or PATH.py:FACTORY")
    if where.endswith(".py") and not Path(where).is_file():
        raise UsageError(f"{flag} {spec}: no such file {where}")
    return where, name


def load_external_policy(
    spec: str, env: MicrogridEnv, params: EnvParams, flag: str = "--external"
) -> Callable[[jax.Array], jax.Array]:
    """The plain policy function that ``spec``'s factory builds for ``env`` and ``params`` (module docstring).

    Raises:
        UsageError: naming ``flag`` and ``spec`` when the module, the factory or its result is not usable.
    """
    where, name = check_spec(spec, flag)
    if where.endswith(".py"):
        module_name = f"jaxmg_external_{Path(where).stem}"
        loader = importlib.util.spec_from_file_location(module_name, where)
        if loader is None or loader.loader is None:
            raise UsageError(f"{flag} {spec}: cannot load {where} as a Python module")
        module = importlib.util.module_from_spec(loader)
        sys.modules[module_name] = module
        loader.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(where)
        except ModuleNotFoundError as error:
            raise UsageError(f"{flag} {spec}: no module {error.name!r}") from None
    factory = getattr(module, name, None)
    if not callable(factory):
        raise UsageError(f"{flag} {spec}: {where} has no function {name!r}")
    act = factory(env, params)
    if not callable(act):
        raise UsageError(f"{flag} {spec}: {name}(env, params) returned {type(act).__name__}, not a function")
    return act


__all__ = ["check_spec", "load_external_policy"]
