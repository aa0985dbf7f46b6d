"""The verifier's device path, tested on the CPU: every tensor a search makes is made on the
device of its boxes and networks.

A CPU-only machine cannot run a search on a GPU, but it can catch what breaks one there: a
constant made without ``device=`` lands on torch's default device. With the default device set
to ``meta`` while a search runs on CPU networks and boxes, every such constant is a meta tensor
and the first operation that meets it with the boxes raises. A search that passes makes
everything on its boxes' device and gives the CPU result bit for bit.
``benchmarks/gpu_check.py`` compares a real GPU with the CPU."""
import contextlib

import numpy as np
import pytest
import torch

import falsifiers.verify as fv
import nlc.certificate as nc
import nlc.controllers as controllers
import nlc.vnets as vnets
import systems
from falsifiers import Condition, Problem, Region, search_device
from falsifiers.coords import Coordinates
from falsifiers.verify import RELAXATIONS, IntervalVerifier, bound_value, bound_violation
from nlc_registry import ParameterError


@contextlib.contextmanager
def _default_meta():
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(None)


def _meta_while(fn):
    """``fn`` run with torch's default device set to ``meta``."""
    def wrapped(*args, **kwargs):
        with _default_meta():
            return fn(*args, **kwargs)
    return wrapped


def _problem(system_name, vname, transform=False):
    system = systems.make(system_name)
    n = system.n_states
    torch.manual_seed(0)
    v = vnets.make(vname, n).double()
    c = controllers.make("none" if system.n_inputs == 0 else "mlp", system).double()
    r = 0.05 * min(min(-a, b) for a, b in zip(system.domain.lower, system.domain.upper))
    if transform:
        region = Region(system.domain, r, transform=Coordinates.whitening(np.diag(np.arange(1.0, n + 1)), system.domain))
    else:
        region = Region(system.domain, r, level=1.0, exclude_ellipsoid=(tuple(map(tuple, np.eye(n))), r * r))
    return Problem(system, v, c, region, Condition(margin_rate=0.01, check_positivity=True))


def _same(a, b):
    assert a.status == b.status and a.stats["boxes"] == b.stats["boxes"]
    assert torch.equal(a.points, b.points) and torch.equal(a.violations, b.violations)


@pytest.mark.parametrize("relaxation", sorted(RELAXATIONS))
@pytest.mark.parametrize("transform", [False, True], ids=["state", "whitened"])
def test_every_relaxation_searches_on_its_boxes_device(relaxation, transform):
    prob = _problem("paper_eq12", "polarnet", transform)
    ref = IntervalVerifier(max_boxes=12, relaxation=relaxation, initial_splits=2)(prob)
    with _default_meta():
        res = IntervalVerifier(max_boxes=12, relaxation=relaxation, initial_splits=2)(prob)
    _same(ref, res)
    lo = torch.tensor([[0.1, -0.3]], dtype=torch.float64)
    hi = lo + 0.05
    with _default_meta():
        up, val = bound_violation(prob, lo, hi, relaxation)
        enc = bound_value(prob, lo, hi, relaxation)
    assert up.device.type == val.lo.device.type == enc.lo.device.type == "cpu"


def _bounds_on_meta_equal_plain(prob):
    """Both bounds (violation and value) on a few boxes, with torch's default device set to
    ``meta`` and without: the same numbers (any tensor made off the boxes' device raises)."""
    lo_d, hi_d = prob.region.domain.tensors(torch.float64)
    gen = torch.Generator().manual_seed(2)
    c = lo_d + (hi_d - lo_d) * torch.rand(6, len(lo_d), generator=gen, dtype=torch.float64)
    lo, hi = torch.maximum(c - 0.05 * (hi_d - lo_d), lo_d), torch.minimum(c + 0.05 * (hi_d - lo_d), hi_d)
    with torch.no_grad():
        plain = (*bound_violation(prob, lo, hi), bound_value(prob, lo, hi))
        with _default_meta():
            meta = (*bound_violation(prob, lo, hi), bound_value(prob, lo, hi))
    for a, b in zip(plain, meta):
        a, b = (a, b) if isinstance(a, torch.Tensor) else (torch.stack([a.lo, a.hi]), torch.stack([b.lo, b.hi]))
        assert b.device.type == "cpu" and torch.equal(torch.nan_to_num(a), torch.nan_to_num(b))


@pytest.mark.parametrize("name", systems.names())
def test_every_system_is_bounded_on_its_boxes_device(name):
    """A system's symbolic form makes its constants where its argument lives (a new system is
    tested here at once)."""
    _bounds_on_meta_equal_plain(_problem(name, "quadratic"))


@pytest.mark.parametrize("vname,cname", [(v, "mlp") for v in vnets.names()] +
                         [("quadratic", c) for c in controllers.names() if c not in ("mlp", "none")])
def test_every_v_network_and_controller_is_bounded_on_its_boxes_device(vname, cname):
    system = systems.make("cartpole")
    torch.manual_seed(1)
    prob = Problem(system, vnets.make(vname, 4).double(), controllers.make(cname, system).double(),
                   Region(system.domain, 0.05), Condition())
    _bounds_on_meta_equal_plain(prob)


def _certify_with_meta_searches(monkeypatch, *args, **kwargs):
    """certify with every search (branch and bound, the faces, the boundary bound, the image of
    a ball) run under a meta default device."""
    monkeypatch.setattr(fv, "_serial", _meta_while(fv._serial))
    monkeypatch.setattr(nc, "_boundary_lower_bound", _meta_while(nc._boundary_lower_bound))
    monkeypatch.setattr(nc.BoundaryProof, "above", _meta_while(nc.BoundaryProof.above))
    monkeypatch.setattr(nc.SublevelHull, "inside", _meta_while(nc.SublevelHull.inside))
    return nc.certify(*args, **kwargs)


def test_a_certificate_searches_on_its_device_and_is_the_cpu_one(monkeypatch):
    """The whole certificate (the grown ellipsoid, the boundary bound, the whitened search)."""
    system = systems.make("paper_eq12")
    u = controllers.make("linear", system).double()
    A, B = system.linearize()
    from nlc.lqr import lyapunov_lmi
    P = lyapunov_lmi(A - B @ u.K.detach().double().numpy())
    v = vnets.make("quadratic", 2, P=P.tolist()).double()
    ref = nc.certify(system, v, u, max_boxes=100_000, coordinates="whitened", grow=True)
    cert = _certify_with_meta_searches(monkeypatch, system, v, u, max_boxes=100_000, coordinates="whitened",
                                       grow=True, device="cpu")
    assert ref.certified and cert.certified, cert.reason
    assert (cert.level, cert.boxes, cert.local.grown_gamma) == (ref.level, ref.boxes, ref.local.grown_gamma)


def test_a_polarnet_sublevel_proof_runs_on_its_device(monkeypatch):
    """The image-of-a-ball proof (6-state PolarNets) and the faces, under a meta default device."""
    torch.manual_seed(6)
    v = vnets.make("polarnet", 6).double()
    dom = systems.Box((-1.0,) * 6, (1.0,) * 6)
    m = nc.sampled_boundary_minimum(type("S", (), {"domain": dom})(), v)
    ref = nc.SublevelHull(v, dom)
    want = ref.inside(0.25 * m, 3_000)
    hull = nc.SublevelHull(v, dom)
    with _default_meta():
        got = hull.inside(0.25 * m, 3_000)
    assert got == want and want[0] is True
    assert all(torch.equal(a, b) for a, b in zip(hull.hull(0.25 * m), ref.hull(0.25 * m)))


def test_search_device_names_what_is_wrong():
    assert search_device("cpu") == torch.device("cpu")
    with pytest.raises(ParameterError, match="'cpu', 'cuda' or 'cuda:N'"):
        search_device("gpu")
    with pytest.raises(ParameterError, match="'cpu', 'cuda' or 'cuda:N'"):
        search_device("meta")
    if not torch.cuda.is_available():
        with pytest.raises(ParameterError, match="install a CUDA build of torch"):
            search_device("cuda")
    with pytest.raises(ParameterError, match="'cpu', 'cuda' or 'cuda:N'"):
        nc.certify(systems.make("paper_eq12"), vnets.make("quadratic", 2), controllers.make("linear",
                   systems.make("paper_eq12")), device="tpu")


def test_networks_on_two_devices_are_refused():
    system = systems.make("paper_eq12")
    prob = Problem(system, vnets.make("quadratic", 2).double(), controllers.make("linear", system).double().to("meta"),
                   Region(system.domain, 0.05), Condition())
    with pytest.raises(ParameterError, match="on one device"):
        IntervalVerifier(max_boxes=10)(prob)

