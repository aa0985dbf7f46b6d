"""Neural Lyapunov control: V networks, controllers, the learner/falsifier loop and analysis.

The public API (each name is imported on first use, so ``import nlc`` stays fast)::

    import nlc
    res = nlc.synthesise(nlc.RunConfig.from_dict({"system": {"name": "paper_eq12"}}))
    cert = nlc.certify(system, vnet, controller)         # a region of attraction {V <= c}
    band = nlc.certify_band(system, vnet, controller, c1, c2)
    vnet = nlc.vnets.make("polarnet", 2); nlc.vnets.names()
    u = nlc.controllers.make("lqr_mlp", system); nlc.controllers.names()

Systems are ``systems.make(name)`` / ``systems.names()``; falsifiers and verifiers
``falsifiers.make(name)`` / ``falsifiers.names()``; every error raised on purpose is an
``nlc.errors.NLCError``.
"""
__version__ = "0.1.0"

_LAZY = {
    "synthesise": ("nlc.loop", "synthesise"),
    "RunConfig": ("nlc.config", "RunConfig"),
    "certify": ("nlc.certificate", "certify"),
    "Certificate": ("nlc.certificate", "Certificate"),
    "certify_band": ("nlc.band", "certify_band"),
    "vnet_from_torch": ("nlc.external", "vnet_from_torch"),
    "controller_from_torch": ("nlc.external", "controller_from_torch"),
    "load_run": ("nlc.rundir", "load_run"),
    "NLCError": ("nlc.errors", "NLCError"),
    "vnets": ("nlc.vnets", None),
    "controllers": ("nlc.controllers", None),
    "trainers": ("nlc.trainers", None),
    "errors": ("nlc.errors", None),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module 'nlc' has no attribute {name!r}")
    import importlib
    module, attr = _LAZY[name]
    mod = importlib.import_module(module)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(__all__)
