"""Start-up hook that registers sb3-ersac's algorithms with rl-zoo3, lazily.

``sb3_ersac_zoo.pth`` (installed into site-packages with sb3-ersac) calls :func:`install` when the
interpreter starts. That only puts :class:`ZooFinder` at the front of ``sys.meta_path``: this module
uses ``sys`` and ``os`` alone (both already loaded by ``site``), so start-up imports nothing else.

When a program later imports one of rl-zoo3's modules below, the finder lets the module execute as
usual and then calls the matching function of :mod:`sb3_ersac.zoo`, which (by then rl-zoo3 has
imported torch and SB3 itself) adds ``ersac`` / ``emac`` to ``rl_zoo3.utils.ALGOS``, their optuna
samplers to ``rl_zoo3.hyperparams_opt``, and points ``ExperimentManager``'s default config for these
algorithms at sb3-ersac's packaged ``hyperparams/``. Nothing else in rl-zoo3 changes.

``SB3_ERSAC_NO_ZOO_HOOK=1`` disables the hook (``python -m sb3_ersac.train`` registers explicitly).
"""

import os
import sys

# rl-zoo3 module -> function of sb3_ersac.zoo called with the freshly executed module.
HOOKS = {
    "rl_zoo3.utils": "on_rl_zoo3_utils",
    "rl_zoo3.hyperparams_opt": "on_rl_zoo3_hyperparams_opt",
    "rl_zoo3.exp_manager": "on_rl_zoo3_exp_manager",
}
DISABLE_VARIABLE = "SB3_ERSAC_NO_ZOO_HOOK"


def _run_hook(fullname, module):
    try:
        from sb3_ersac import zoo

        getattr(zoo, HOOKS[fullname])(module)
    except Exception as error:  # never break stock rl-zoo3 because of sb3-ersac
        import warnings

        warnings.warn(
            f"sb3-ersac could not register with rl-zoo3 when {fullname} was imported ({error!r}); rl-zoo3's own "
            "algorithms are unaffected. `python -m sb3_ersac.train` registers explicitly and shows the full error.",
            RuntimeWarning,
            stacklevel=2,
        )


class _HookedLoader:
    """Wraps a module's real loader: executes the module, then runs the hook."""

    def __init__(self, loader, fullname):
        self._loader = loader
        self._fullname = fullname

    def __getattr__(self, name):
        return getattr(self._loader, name)

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        # The module (and anything inspecting it later) sees its real loader.
        if getattr(module, "__spec__", None) is not None:
            module.__spec__.loader = self._loader
        module.__loader__ = self._loader
        self._loader.exec_module(module)
        _run_hook(self._fullname, module)


class ZooFinder:
    """Meta-path finder that only intercepts the few rl-zoo3 modules named in :data:`HOOKS`."""

    def __init__(self):
        self._searching = set()

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in HOOKS or fullname in self._searching:
            return None
        self._searching.add(fullname)
        try:
            for finder in sys.meta_path:
                find_spec = getattr(finder, "find_spec", None)
                if finder is self or find_spec is None:
                    continue
                spec = find_spec(fullname, path, target)
                if spec is not None:
                    break
            else:
                return None
        finally:
            self._searching.discard(fullname)
        if spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        spec.loader = _HookedLoader(spec.loader, fullname)
        return spec

    def invalidate_caches(self):
        pass


def install():
    """Put the finder at the front of ``sys.meta_path`` (once). Called by ``sb3_ersac_zoo.pth``."""
    if os.environ.get(DISABLE_VARIABLE, "") not in ("", "0"):
        return
    if any(type(finder).__name__ == "ZooFinder" and type(finder).__module__ == __name__ for finder in sys.meta_path):
        return
    sys.meta_path.insert(0, ZooFinder())
