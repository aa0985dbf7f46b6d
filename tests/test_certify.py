"""The local certificate against closed forms, and certificates checked against simulation."""
import json

import numpy as np
import pytest
import torch

import nlc.controllers as controllers
import nlc.vnets as vnets
import systems
from nlc.analysis import simulate
from nlc.certificate import certify, local_certificate
from nlc.lqr import lyapunov_lmi
from nlc.verify import main as verify_main
from tests.networks import scaling_polarnet


def test_rigid_body_closed_form():
    # u = -w: A = -J^{-1}, so A^T P + P A = -I gives P = J / 2, and the gyroscopic term does
    # no work: (x^T P x)' = -|w|^2 exactly, so the certificate holds on the whole domain ball
    sys_ = systems.make("rigid_body")
    u = controllers.make("linear", sys_, K=np.eye(3).tolist()).double()
    loc = local_certificate(sys_, u)
    assert loc.ok
    np.testing.assert_allclose(loc.P, np.diag(sys_.inertia) / 2, rtol=1e-6)
    assert loc.rho == pytest.approx(1.0, rel=1e-5)


def test_the_radius_search_finds_the_first_radius_the_scan_would():
    """``_first_true`` (the local certificate's search over its radii) against a scan of every
    index: for every length up to 40 and every switch index (or none), the same index, in at
    most about 2 log2 of it calls; and for arbitrary predicates an index where the predicate
    holds and, unless it is 0, fails just before (the radius found is one the rule accepts)."""
    import math as _math
    import random

    from nlc.certificate import _first_true
    for n in range(1, 41):
        for t in range(n + 1):  # false below t, true from t on (t = n: never)
            calls = []
            pred = lambda k: calls.append(k) or k >= t
            k = _first_true(pred, n)
            assert k == (t if t < n else None), (n, t)
            assert len(calls) <= 2 * _math.ceil(_math.log2(t + 2)) + 2, (n, t, calls)
    rng = random.Random(0)
    for _ in range(2000):
        n = rng.randint(1, 30)
        bits = [rng.random() < 0.3 for _ in range(n)]
        k = _first_true(lambda i: bits[i], n)
        if k is None:
            assert not any(bits[i] for i in (0, 1, 3, 7, 15, n - 1) if i < n)
        else:
            assert bits[k] and (k == 0 or not bits[k - 1])


@pytest.mark.parametrize("system,K", [("van_der_pol", [[0.0, 0.0]]), ("scalar_fig1", [[-1.0]])])
def test_unstable_origin_is_not_certified(system, K):
    sys_ = systems.make(system)
    u = controllers.make("linear", sys_, K=K).double()
    loc = local_certificate(sys_, u)
    assert not loc.ok and "not Hurwitz" in loc.reason
    v = vnets.make("quadratic", sys_.n_states).double()
    cert = certify(sys_, v, u, max_boxes=50_000)
    assert not cert.certified and cert.status == "unknown" and "not Hurwitz" in cert.reason


def _cartpole_closed_form(scale=0.5):
    import scipy.linalg as sl
    cp = systems.make("cartpole", domain=[scale] * 4)
    A, B = cp.linearize()
    K = B.T @ sl.solve_continuous_are(A, B, np.eye(4), np.eye(1))
    P = sl.solve_continuous_lyapunov((A - B @ K).T, -np.eye(4))
    return cp, vnets.make("quadratic", 4, P=P.tolist()).double(), controllers.make("linear", cp, K=K.tolist()).double()


def test_the_cart_pole_closed_form_is_certified_and_agrees_with_simulation():
    """4 states: LQR with the quadratic V of its Lyapunov equation (P A + A^T P = -I), on the
    box scaled to half. Unknown after 20,000,000 boxes while grad V . F was bounded product by
    product; certified once the products' quadratic parts are bounded together."""
    cp, v, u = _cartpole_closed_form()
    cert = certify(cp, v, u, max_boxes=400_000)
    assert cert.certified, cert.reason
    assert cert.coordinates == "whitened"  # the default above 3 states
    # V' < 0 is proved on {V <= c2} outside the local ellipsoid (the verifier's exclude_ellipsoid),
    # grown first on the quadratic itself; no phase proves a sublevel set of V inside it any more
    assert "outside the local ellipsoid" in cert.reason
    assert cert.local.grown_gamma > 50 * cert.local.gamma
    _certified_set_converges(cp, v, u, cert.level, samples=200_000, keep=200, least=20, t_final=20.0)


def _certified_set_converges(sys_, v, u, level, samples, keep, least, t_final):
    """States sampled in ``{V <= level}`` (at least ``least`` of them) all converge in simulation."""
    x = sys_.domain.sample(samples, torch.Generator().manual_seed(0))
    with torch.no_grad():
        inside = x[v(x) <= level][:keep]
    assert len(inside) > least
    tr = simulate(sys_, u, inside, t_final=t_final, dt=0.01, converge_tol=1e-3)
    assert tr.converged.all()


def test_bound_quadratic_encloses_the_form_on_dense_samples():
    from falsifiers import Condition, Problem, Region
    from falsifiers.verify import bound_quadratic
    cp, v, u = _cartpole_closed_form()
    P = torch.tensor([[4.0, 1.0, 0.5, 0.0], [1.0, 3.0, 0.2, 0.1], [0.5, 0.2, 2.0, -0.3], [0.0, 0.1, -0.3, 1.0]],
                     dtype=torch.float64)
    prob = Problem(cp, v, u, Region(cp.domain, 0.0), Condition())
    g = torch.Generator().manual_seed(0)
    lo = torch.rand(16, 4, generator=g, dtype=torch.float64) - 0.5
    hi = lo + 0.2 * torch.rand(16, 4, generator=g, dtype=torch.float64)
    q = bound_quadratic(prob, lo, hi, P)
    pts = lo[:, None] + (hi - lo)[:, None] * torch.rand(16, 5000, 4, generator=g, dtype=torch.float64)
    vals = torch.einsum("bki,ij,bkj->bk", pts, P, pts)
    assert (vals >= q.lo[:, None]).all() and (vals <= q.hi[:, None]).all()
    assert ((q.hi - q.lo) <= (vals.max(1).values - vals.min(1).values) * 3 + 1e-12).all()  # and tight


def _lqr_pair():
    sys_ = systems.make("paper_eq12")
    u = controllers.make("linear", sys_).double()
    A, B = sys_.linearize()
    P = lyapunov_lmi(A - B @ u.K.detach().double().numpy())
    return sys_, vnets.make("quadratic", 2, P=P.tolist()).double(), u, P


def test_certified_region_agrees_with_simulation():
    sys_, v, u, _ = _lqr_pair()
    cert = certify(sys_, v, u, max_boxes=200_000)
    assert cert.certified, cert.reason
    assert 0 < cert.level and 0 < cert.area_fraction < 1
    # every state sampled in the certified sublevel set converges in simulation
    _certified_set_converges(sys_, v, u, cert.level, samples=20000, keep=400, least=100, t_final=30.0)


def test_without_a_positive_boundary_minimum_each_level_is_proved_on_the_faces(monkeypatch):
    """Where the sound minimum of V on the boundary is not positive (6-state PolarNets), the
    levels are tried below V's sampled boundary minimum, each gated by its own proof of V > c on
    the faces. Forced here on the LQR pair: the same level is certified as from the sound
    minimum (within its 0.5%), the boundary's boxes are counted, and the set converges."""
    import nlc.certificate as nc
    sys_, v, u, _ = _lqr_pair()
    ref = certify(sys_, v, u, max_boxes=200_000)
    monkeypatch.setattr(nc, "_boundary_lower_bound", lambda *a, **k: (-1e-12, 7))
    seen, faces = [], []
    above = nc.BoundaryProof.above

    def counted(self, c, m):
        seen.append(c)
        out = above(self, c, m)
        faces.append(out[1])
        return out

    monkeypatch.setattr(nc.BoundaryProof, "above", counted)
    cert = certify(sys_, v, u, max_boxes=200_000)
    assert ref.certified and cert.certified, cert.reason
    top = nc.sampled_boundary_minimum(sys_, v.double()) * nc._TOP
    assert seen[0] == cert.level == top and abs(cert.level - ref.level) <= 0.006 * ref.level
    assert sum(faces) > 0 and cert.boxes >= 7 + sum(faces)  # the faces' boxes in the count
    _certified_set_converges(sys_, v, u, cert.level, samples=20000, keep=400, least=100, t_final=30.0)


@pytest.mark.parametrize("n", [2, 3, 6])
def test_the_sublevel_hull_holds_every_sampled_state_below_the_level(n):
    """A random PolarNet on (-1, 1)^n, levels as fractions of V's least sampled boundary value
    m: a level proved inside the domain has every sampled state of ``{V <= c}`` in its hull,
    one above m is never proved, a quarter of m is proved and twice m refuted."""
    import nlc.certificate as nc
    torch.manual_seed(n)
    v = vnets.make("polarnet", n).double()
    dom = systems.Box((-1.0,) * n, (1.0,) * n)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        m = float(v(dom.boundary_sample(100_000, g, dtype=torch.float64)).min())
        x = dom.sample(200_000, g, dtype=torch.float64)
        vx = v(x)
    hull = nc.SublevelHull(v, dom)
    verdicts = {}
    for f in (0.25, 0.5, 1.05, 2.0):
        c = f * m
        ok, used, why, _ = hull.inside(c, 5_000)
        verdicts[f] = ok
        if ok:
            lo, hi = hull.hull(c)
            # states of {V <= c}: sampled in the box, and Psi^{-1} of points of the ball and of its sphere
            z = torch.randn(20_000, n, generator=g, dtype=torch.float64)
            z = z / z.norm(dim=-1, keepdim=True) * c ** 0.5 * torch.rand(20_000, 1, generator=g, dtype=torch.float64) \
                .pow(1 / n).clamp(min=0.999 * (torch.arange(20_000) % 2)[:, None])  # every other one on the sphere
            with torch.no_grad():
                inside = torch.cat([x[vx <= c], v.psi_inverse(z)])
            assert ((inside >= lo) & (inside <= hi)).all()
            d_lo, d_hi = dom.tensors(torch.float64)
            assert (lo >= d_lo).all() and (hi <= d_hi).all()
        assert not (f > 1 and ok), (f, why)
    assert verdicts[0.25] is True and verdicts[2.0] is False
    assert hull.hull(0.2 * m) is not None and hull.hull(3 * m) is None  # a proof holds below its level


class _Rotation(systems.System):
    """x' = -x + 0.5 (x1, -x0) on (-1, 1)^2: |x|^2 decreases everywhere but at 0."""

    n_states, n_inputs = 2, 0
    domain = systems.Box((-1.0, -1.0), (1.0, 1.0))

    def f(self, x, u):
        return torch.stack([-x[..., 0] + 0.5 * x[..., 1], -x[..., 1] - 0.5 * x[..., 0]], -1)

    def f_symbolic(self, x, u, ops):
        return [-x[0] + 0.5 * x[1], -x[1] - 0.5 * x[0]]


def test_a_polarnet_level_is_proved_inside_the_domain_and_its_search_narrowed(monkeypatch):
    """Where the faces give no positive bound (6-state PolarNets), a PolarNet's level is proved
    as the image of a ball (SublevelHull) and V' < 0 is searched on the hull alone. Forced on a
    near-identity PolarNet (V close to |x|^2): certified at the level the faces certify, every
    search ran on a box inside the domain that holds its sampled sublevel set, and the set
    converges."""
    import nlc.certificate as nc
    sys_ = _Rotation()
    torch.manual_seed(0)
    v = vnets.make("polarnet", 2).double()
    with torch.no_grad():
        for layer in v.flow:
            for net in (layer.f_s, layer.f_t):
                net.layers[-1].weight.mul_(0.3)
    u = controllers.make("none", sys_).double()
    monkeypatch.setattr(nc, "_boundary_lower_bound", lambda *a, **k: (-1e-12, 7))
    monkeypatch.setattr(nc, "_TOP", 0.3)  # a level well inside: its hull is a small box
    narrowed = []
    real = nc._narrowed
    monkeypatch.setattr(nc, "_narrowed", lambda *a: narrowed.append(real(*a)) or narrowed[-1])
    cert = certify(sys_, v, u, max_boxes=100_000)
    assert cert.certified, cert.reason
    assert cert.level == nc.sampled_boundary_minimum(sys_, v) * nc._TOP and len(narrowed) == 1
    dom = narrowed[0].region.domain
    lo, hi = (torch.tensor(b, dtype=torch.float64) for b in (dom.lower, dom.upper))
    assert (lo > -0.9).all() and (hi < 0.9).all() and narrowed[0].region.level == cert.level
    x = sys_.domain.sample(100_000, torch.Generator().manual_seed(1), dtype=torch.float64)
    with torch.no_grad():
        inside = x[v(x) <= cert.level]
    assert len(inside) > 500 and ((inside >= lo) & (inside <= hi)).all()
    _certified_set_converges(sys_, v, u, cert.level, samples=20000, keep=300, least=100, t_final=20.0)


def test_a_wrong_inverse_flow_is_caught_and_the_faces_prove_the_level_instead(monkeypatch):
    """The image-of-a-ball proof rests on preimage_symbolic inverting V's flow; that is checked
    on samples (nlc.premises.check_preimage) before it is used, and a network whose inverse is
    wrong (here the first layer's inverse is the identity) is proved on the faces alone."""
    import nlc.certificate as nc
    from nlc.premises import check_preimage
    sys_ = _Rotation()
    torch.manual_seed(0)
    v = vnets.make("polarnet", 2).double()
    assert check_preimage(v, sys_.domain) is None
    monkeypatch.setattr(v.flow[0], "inverse_symbolic", lambda z, ops: z)
    assert "preimage_symbolic must invert the flow" in check_preimage(v, sys_.domain)
    made = []
    monkeypatch.setattr(nc, "_boundary_lower_bound", lambda *a, **k: (-1e-12, 7))
    monkeypatch.setattr(nc.SublevelHull, "__init__", lambda self, *a, **k: made.append(1) or None)
    nc.certify(sys_, v, controllers.make("none", sys_).double(), max_boxes=5_000)
    assert made == []


def test_a_level_refuted_on_the_boundary_is_not_certified(monkeypatch):
    """A boundary proof that fails sends the ladder down, and the reason names the boundary."""
    import nlc.certificate as nc
    sys_, v, u, _ = _lqr_pair()
    monkeypatch.setattr(nc, "_boundary_lower_bound", lambda *a, **k: (0.0, 1))
    monkeypatch.setattr(nc, "_TOP", 1.5)  # above V's boundary minimum: refuted there
    cert = certify(sys_, v, u, max_boxes=200_000, level_steps=1)
    assert not cert.certified and cert.status == "unknown"
    assert "a point of the domain boundary has V <=" in cert.reason


def _saved_lqr_run(d):
    """A run directory holding the LQR pair (what nlc.verify loads)."""
    sys_, v, u, P = _lqr_pair()
    cfg = {"system": "paper_eq12", "vnet": {"name": "quadratic", "params": {"P": P.tolist()}},
           "controller": {"name": "linear", "params": {}}}
    (d / "config.json").write_text(json.dumps(cfg))
    torch.save(v.float().state_dict(), d / "vnet.pt")
    torch.save(u.float().state_dict(), d / "controller.pt")


def test_nlc_verify_cli(tmp_path, capsys):
    _saved_lqr_run(tmp_path)
    assert verify_main([str(tmp_path), "--device", "cpu"]) == 0
    out = json.loads((tmp_path / "verify.json").read_text())
    assert out["certified"] and out["level"] > 0 and out["boxes"] > 0
    assert verify_main([str(tmp_path / "missing")]) == 2
    capsys.readouterr()
    assert verify_main([str(tmp_path), "--device", "tpu"]) == 2
    assert "device must be 'cpu', 'cuda' or 'cuda:N'" in capsys.readouterr().err


class _SlowClock:
    """A perf_counter that advances 1000 s at every call: a machine under heavy load."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 1000.0
        return self.t


def test_verdict_does_not_depend_on_the_clock(monkeypatch):
    sys_, v, u, _ = _lqr_pair()
    idle = certify(sys_, v, u)
    import falsifiers.verify as fv
    import nlc.certificate as nc
    clock = _SlowClock()
    monkeypatch.setattr(fv.time, "perf_counter", clock)
    monkeypatch.setattr(nc.time, "perf_counter", clock)
    busy = certify(sys_, v, u)
    assert idle.certified and busy.certified
    assert (busy.status, busy.level, busy.boxes) == (idle.status, idle.level, idle.boxes)
    timed = certify(sys_, v, u, time_limit=1.0)  # the patched clock jumps 1000 s a call: it fires
    assert not timed.certified and timed.status == "unknown" and timed.stopped_by == "time_limit"


def test_box_budget_is_reported_as_the_stop_reason():
    sys_, v, u, _ = _lqr_pair()
    cert = certify(sys_, v, u, max_boxes=200)
    assert not cert.certified and cert.stopped_by == "max_boxes" and cert.boxes <= 200 + 8192
    with pytest.raises(ValueError, match="max_boxes"):
        certify(sys_, v, u, max_boxes=0)


def test_nlc_verify_json_and_budgets(tmp_path, capsys):
    _saved_lqr_run(tmp_path)
    capsys.readouterr()
    assert verify_main([str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "certified" and out["boxes"] > 0 and out["stopped_by"] is None
    full = out
    assert verify_main([str(tmp_path), "--json", "--max-boxes", "100"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "unknown" and out["stopped_by"] == "max_boxes"
    for bad in (["--max-boxes", "0"], ["--max-boxes", "x"], ["--time-limit", "-1"]):
        assert verify_main([str(tmp_path), *bad]) == 2
        assert "expected a positive" in capsys.readouterr().err
    assert verify_main([str(tmp_path), "--fill", "-1"]) == 2
    assert "expected an integer >= 0" in capsys.readouterr().err
    # bisected once or split to fill the batches: the same level (the same rungs are proved)
    assert verify_main([str(tmp_path), "--json", "--fill", "0"]) == 0
    once = json.loads(capsys.readouterr().out)
    assert once["status"] == "certified" and once["level"] == full["level"]
    with pytest.raises(ValueError, match="fill"):
        certify(*_lqr_pair()[:3], fill=-2)


def test_nlc_verify_scheduler_errors(tmp_path, capsys):
    # --jobs N on worker processes gives the serial verdict and level: tests/test_cli.py
    # (test_user_system_from_a_file_reaches_run_verify_and_resume, from a fresh interpreter);
    # the split search's boxes equal the serial one's: tests/test_verifier.py
    pytest.importorskip("dask.distributed", reason="the parallel verifier needs dask: pip install 'dask[distributed]'")
    _saved_lqr_run(tmp_path)
    capsys.readouterr()
    assert verify_main([str(tmp_path), "--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "0.5"]) == 2
    assert "could not reach the Dask scheduler" in capsys.readouterr().err
    assert verify_main([str(tmp_path), "--jobs", "2", "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert verify_main([str(tmp_path), "--relaxation", "zonotope"]) == 2


@pytest.mark.parametrize("relaxation", ["affine", "centred"])
def test_relaxations_certify_the_same_pair(relaxation):
    sys_, v, u, _ = _lqr_pair()
    cert = certify(sys_, v, u, relaxation=relaxation)
    assert cert.certified, cert.reason


def test_whitened_coordinates_certify_the_same_level():
    sys_, v, u, _ = _lqr_pair()
    plain = certify(sys_, v, u)
    white = certify(sys_, v, u, coordinates="whitened")
    assert plain.certified and white.certified
    assert (plain.coordinates, white.coordinates) == ("state", "whitened")  # auto is the state up to 3 states
    assert plain.boxes == certify(sys_, v, u, coordinates="state").boxes
    assert white.level == pytest.approx(plain.level)
    with pytest.raises(ValueError, match="coordinates"):
        certify(sys_, v, u, coordinates="polar")


@pytest.mark.slow
def test_the_committed_cart_pole_polarnet_is_certified(tmp_path, capsys):
    """The 4-state example the README names (about 12 s idle): nlc.verify with 4,000,000 boxes
    in whitened coordinates certifies the saved PolarNet and controller (12,594 boxes, level
    0.0023668; 28,330 before the coarse starts, 37,712 at 0.0023373 before the sum-of-squares
    bound, 46,640 before the derivatives' symbols, 96,600 before the box QP, 200,194 before
    the Taylor remainder and dot's joint axis bound, 462,020 before PolarNet's layers were
    tracked; benchmarks/README.md has each step)."""
    import shutil
    from pathlib import Path
    src = Path(__file__).resolve().parents[1] / "benchmarks/results/examples/cartpole__cegis__polarnet__s0"
    run = tmp_path / "run"
    shutil.copytree(src, run)
    assert verify_main([str(run), "--max-boxes", "4000000", "--coordinates", "whitened", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["certified"] and out["boxes"] == 12_594 and out["level"] == pytest.approx(0.0023668, rel=1e-4)


def test_the_grown_ellipsoid_stops_short_of_the_closed_loops_other_equilibria():
    """paper_eq12 under LQR has equilibria besides 0 (x1 = +-0.54): no ellipsoid that holds one
    can be in the region of attraction, so growing the local ellipsoid on x^T P x must stop
    before it, however large the budget; states sampled in the grown ellipsoid converge."""
    from nlc.analysis import closed_loop_equilibria
    from nlc.certificate import _grow_ellipsoid
    sys_ = systems.make("paper_eq12")
    u = controllers.make("linear", sys_).double()
    others = closed_loop_equilibria(sys_, u)
    assert others, "the test needs a closed loop with another equilibrium"
    loc = local_certificate(sys_, u)
    P, gamma, r, used = _grow_ellipsoid(sys_, u, loc, 400_000, "affine", "widest")
    P = torch.tensor(P, dtype=torch.float64)
    assert gamma > 10 * loc.gamma  # it did grow
    for p in others:
        x = torch.tensor(p.x, dtype=torch.float64)
        assert float(x @ P @ x) > gamma, p.x
    assert float(r) ** 2 * float(torch.linalg.eigvalsh(P).max()) < gamma  # its ball lies inside
    x = sys_.domain.sample(100_000, torch.Generator().manual_seed(0))
    inside = x[((x @ P) * x).sum(-1) <= gamma][:60]
    assert len(inside) >= 20
    tr = simulate(sys_, u, inside, t_final=20.0, dt=0.01, converge_tol=1e-3)
    assert tr.converged.all()


@pytest.mark.parametrize("divisor,tail", [
    (5, [(0.5, "verified"), (0.75, "unknown")]),   # sqrt(2) above the highest rung proved, 2^(3/4) not
    (6, [(0.5, "unknown"), (0.25, "verified")]),  # sqrt(2) not, 2^(1/4)
])
def test_a_level_that_fails_is_followed_by_a_ladder_up_from_far_below(divisor, tail):
    """When the top level (below V's bound on the boundary) is not proved, the levels tried
    double up from 1/32 of it, every rung with all of the budget left (the halving descent it
    replaced gave the lowest levels too few boxes on a 4-state cart-pole), the first failure
    ends the ladder, the factor 2 above the highest rung proved is halved twice in log2
    (``2^tail`` above it), and the certificate is the highest rung proved. The verifier here
    answers ``unknown`` above ``1 / divisor`` of the top level (an answer that is always sound)."""
    from falsifiers import Status
    from falsifiers.base import Result
    from falsifiers.verify import IntervalVerifier

    sys_, v, u, _ = _lqr_pair()
    calls = []

    class Cautious(IntervalVerifier):
        def _run(self, problem, warm_starts=None):
            level = problem.region.level
            if not calls or level > calls[0][0] / divisor:  # the top level is not searched at all
                res = Result(Status.UNKNOWN, torch.zeros(0, 2), torch.zeros(0), {"boxes": 1, "stop_reason": "max_boxes"})
            else:
                res = super()._run(problem, warm_starts)
            calls.append((level, res.status))
            return res

    cert = certify(sys_, v, u, annulus_verifier=Cautious(max_boxes=200_000))
    levels = [lv for lv, _ in calls]
    top = levels[0]
    assert levels[1:] == [pytest.approx(top / 2 ** k, rel=1e-12) for k in (5, 4, 3, 2)] + \
        [pytest.approx(top * 2 ** e / 8, rel=1e-12) for e, _ in tail]
    status = {"verified": Status.VERIFIED, "unknown": Status.UNKNOWN}
    assert [st for _, st in calls[1:]] == [Status.VERIFIED] * 3 + [Status.UNKNOWN] + [status[k] for _, k in tail]
    best = max(e for e, k in tail if k == "verified")
    assert cert.certified and cert.level == pytest.approx(top * 2 ** best / 8, rel=1e-12)
    _certified_set_converges(sys_, v, u, cert.level, samples=100_000, keep=100, least=20, t_final=20.0)


def test_a_certificate_held_below_counterexamples_carries_them():
    """When the top level is refuted, the ladder climbs its fixed rungs, but none at or above the
    least V of the points found (a set that holds one is false), and the certificate it gives names those points (the loop trains on them and goes on). The
    verifier here refutes the top level with one point, where V is a tenth of the top."""
    from falsifiers import Status
    from falsifiers.base import Result
    from falsifiers.verify import IntervalVerifier

    sys_, v, u, _ = _lqr_pair()
    tops = []

    class Refuting(IntervalVerifier):
        def _run(self, problem, warm_starts=None):
            if tops:
                return super()._run(problem, warm_starts)
            tops.append(problem.region.level)
            direction = torch.tensor([[1.0, 0.3]], dtype=torch.float64)
            with torch.no_grad():
                scale = (0.1 * problem.region.level / float(v(direction))) ** 0.5
            return Result(Status.COUNTEREXAMPLES, scale * direction, torch.ones(1), {"boxes": 1})

    cert = certify(sys_, v, u, annulus_verifier=Refuting(max_boxes=200_000))
    assert cert.certified and cert.level <= 0.1 * tops[0]
    assert cert.counterexamples is not None and len(cert.counterexamples) == 1
    assert "held below 1 points with V' >= 0" in cert.reason and cert.as_dict()["n_counterexamples"] == 1
    plain = certify(sys_, v, u, max_boxes=200_000)  # the top level proved: nothing held it
    assert plain.certified and plain.counterexamples is None and plain.level > cert.level


@pytest.mark.parametrize("refute_rungs", [False, True])
def test_the_ladder_goes_below_its_first_rung_when_points_with_v_dot_nonnegative_lie_under_it(refute_rungs):
    """Points with ``V' >= 0`` at a hundredth of the top level: every rung of the fixed ladder
    (from 1/32 of the top level up) holds one. The ladder starts at the first rung below the
    least V found, 2^-7 of the top level, whether that point came with the top level's search
    or (``refute_rungs``) each rung's own search finds one just inside its set and sends the
    ladder one rung lower; then 2^(1/4) above it is proved (sqrt(2) is refuted or skipped)."""
    from falsifiers import Status
    from falsifiers.base import Result
    from falsifiers.verify import IntervalVerifier

    sys_, v, u, _ = _lqr_pair()
    tops, direction = [], torch.tensor([[1.0, 0.3]], dtype=torch.float64)

    def point(value):
        with torch.no_grad():
            return (value / float(v(direction))) ** 0.5 * direction

    class Refuting(IntervalVerifier):
        def _run(self, problem, warm_starts=None):
            level = problem.region.level
            if not tops:
                tops.append(level)
            top = tops[0]
            if level == top or (level > top / 100 and refute_rungs):
                x = point(0.99 * level if refute_rungs else top / 100)
                return Result(Status.COUNTEREXAMPLES, x, torch.ones(1), {"boxes": 1})
            if level > top / 100:
                return Result(Status.UNKNOWN, torch.zeros(0, 2), torch.zeros(0), {"boxes": 1, "stop_reason": "max_boxes"})
            return super()._run(problem, warm_starts)

    cert = certify(sys_, v, u, annulus_verifier=Refuting(max_boxes=200_000))
    assert cert.certified and cert.level == pytest.approx(tops[0] * 2 ** -7 * 2 ** 0.25, rel=1e-12)
    assert len(cert.counterexamples) == (3 if refute_rungs else 1)  # the top level's, then 1/32's and 1/64's
    _certified_set_converges(sys_, v, u, cert.level, samples=100_000, keep=50, least=10, t_final=20.0)


def test_a_search_stopped_by_its_budget_proves_the_levels_below_its_undecided_boxes():
    """``_below_unproved``: V = |x|^2 on a spiral whose ``V' >= 0`` only on a disc of radius
    1e-3 about (0.5, 0.3) (V about 0.339 there), searched at level 0.9 with too few boxes to
    finish or to reach the disc: the level given is below V on that disc (the boxes left
    include the unsearched frontier, not only the boxes at the minimum width), below V's
    lower bound on every box left, and a complete search proves it; a search that found the
    disc's points, or a result without its boxes, gives none."""
    from dataclasses import replace

    import falsifiers
    from falsifiers import Region, Status
    from falsifiers.base import Result
    from falsifiers.verify import bound_value
    from nlc.certificate import _below_unproved
    from tests.test_falsifiers import _problem

    p = _problem(threshold=1e-7)
    prob = replace(p, region=Region(p.system.domain, 0.1, level=0.9))
    disc = torch.tensor([0.5, 0.3], dtype=torch.float64)
    least_bad = float((disc.norm() - 2e-3) ** 2)
    levels = []
    for budget in (400, 800):
        res = falsifiers.make("interval", max_boxes=budget)(prob)
        assert res.status == Status.UNKNOWN and res.stats["stop_reason"] == "max_boxes"
        c, used = _below_unproved(prob, res, "affine")
        assert used >= len(res.searched) > 0
        assert 0 < c < least_bad
        lows = bound_value(prob, res.searched[:, 0], res.searched[:, 1]).lo
        assert c >= float(lows.min()) * (1 - 1e-6)  # refined: never below the boxes' own bound
        t = torch.rand(len(res.searched), 2000, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        pts = res.searched[:, None, 0] + (res.searched[:, None, 1] - res.searched[:, None, 0]) * t
        with torch.no_grad():
            assert c < float(prob.vnet(pts.reshape(-1, 2)).min())  # below V on every box left
        assert falsifiers.make("interval", max_boxes=200_000)(replace(prob, region=replace(prob.region, level=c))).status \
            == Status.VERIFIED
        levels.append(c)
    assert levels[1] > levels[0]  # more boxes, a higher level (0.282 and 0.336 measured)
    found = falsifiers.make("interval", max_boxes=200_000)(prob)
    assert found.status == Status.COUNTEREXAMPLES and _below_unproved(prob, found, "affine") == (0.0, 0)
    bare = Result(Status.UNKNOWN, torch.zeros(0, 2), torch.zeros(0), {"boxes": 1, "stop_reason": "max_boxes"})
    assert _below_unproved(prob, bare, "affine") == (0.0, 0)


def test_the_boxes_left_are_refined_for_v_alone_where_their_bound_is_loose():
    """A wide box left by a search (``[0.3, 0.9]^2``, a perturbed 2-state PolarNet): V's bound
    on the whole box is far below V's least value there, and bounding V on halves of the boxes
    holding the least bound, in rounds (within about twice the boxes left plus 64), raises the
    level towards that least value, never above it (4,000,000 samples of the box)."""
    from dataclasses import replace
    from falsifiers import Region, Status
    from falsifiers.base import Result
    from falsifiers.verify import bound_value
    from nlc.certificate import _below_unproved
    from tests.test_falsifiers import _problem

    torch.manual_seed(0)
    p = _problem(threshold=1e-7)
    v = vnets.make("polarnet", 2).double()
    with torch.no_grad():
        for q in v.parameters():
            q.add_(0.3 * torch.randn_like(q))
    prob = replace(p, vnet=v, region=Region(p.system.domain, 0.1, level=1e6))
    box = torch.tensor([[[0.3, 0.3], [0.9, 0.9]]], dtype=torch.float64)
    res = Result(Status.UNKNOWN, torch.zeros(0, 2), torch.zeros(0), {"boxes": 1, "stop_reason": "max_boxes"})
    res.searched = box
    coarse = float(bound_value(prob, box[:, 0], box[:, 1]).lo)
    pts = 0.3 + 0.6 * torch.rand(4_000_000, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    with torch.no_grad():
        least = float(v(pts).min())
    c, used = _below_unproved(prob, res, "affine")
    assert coarse < c < least and c > 0.9 * least  # 0, 0.175 and 0.180 measured
    assert 1 < used <= 2 * 1 + 64  # within the budget: twice the boxes left plus 64 (127 before a round was capped)
    # an allowance below that budget caps it too, and one below the boxes left leaves their first bound only
    assert _below_unproved(prob, res, "affine", allowance=9)[1] <= 9
    assert _below_unproved(prob, res, "affine", allowance=0)[1] == 1


def test_a_top_level_stopped_by_its_budget_certifies_the_grid_level_below_its_undecided_boxes():
    """The certificate when the top level's search runs out of boxes and no rung above its
    undecided boxes is proved: the level below those boxes (0.282 on the spiral of the test
    above, top level 1), taken down to the ladder's grid (``top 2^(-j/4)``: 0.25), with the
    rungs at or below it not searched again; the set converges in simulation. The verifier
    here searches the top level with 400 boxes and answers ``unknown`` (without boxes) for
    every rung."""
    from falsifiers import Status
    from falsifiers.base import Result
    from falsifiers.verify import IntervalVerifier
    from nlc.certificate import _below_unproved
    from tests.test_falsifiers import _problem

    p = _problem(threshold=1e-7)
    calls, free = [], []

    class TopOnly(IntervalVerifier):
        def _run(self, problem, warm_starts=None):
            calls.append(problem.region.level)
            if len(calls) == 1:
                res = IntervalVerifier(max_boxes=400)._run(problem, warm_starts)
                free.append(_below_unproved(problem, res, "affine")[0])
                return res
            return Result(Status.UNKNOWN, torch.zeros(0, 2), torch.zeros(0), {"boxes": 1, "stop_reason": "max_boxes"})

    cert = certify(p.system, p.vnet, p.controller, annulus_verifier=TopOnly(max_boxes=200_000))
    top = calls[0]
    assert 0.25 * top < free[0] < 2 ** -0.75 * top
    assert cert.certified and cert.level == pytest.approx(0.25 * top, rel=1e-12)
    assert calls[1:] and all(lv > cert.level for lv in calls[1:])  # no rung at or below it was searched
    # the set holds no point with V' >= 0 (the spiral's are on the disc at V = 0.339), at dense samples
    x = p.system.domain.sample(200_000, torch.Generator().manual_seed(0))
    with torch.no_grad():
        x = x[(p.vnet(x) <= cert.level) & (x.norm(dim=-1) > 1e-3)]
    assert len(x) > 10_000 and float(p.violation(x).detach().max()) < 0


def test_serial_and_split_searches_certify_the_same_level_with_counterexamples(threaded_executor):
    """V = |x|^2 on a system with a second equilibrium at (0.5, 0): the top level is refuted,
    and the two searches find different counterexamples first (serial 0.22583 and split
    0.24999976 before the ladder's rungs were fixed fractions of the top level)."""
    from tests.test_soundness import SecondEquilibrium
    sys_ = SecondEquilibrium()
    v = vnets.make("quadratic", 2, P=[[1.0, 0.0], [0.0, 1.0]]).double()
    u = controllers.make("none", sys_).double()
    # three rungs are enough for the ladder's point (its rungs are fixed fractions of the top)
    serial = certify(sys_, v, u, max_boxes=100_000, level_steps=3)
    split = certify(sys_, v, u, max_boxes=100_000, executor=threaded_executor, level_steps=3)
    assert serial.certified and split.certified
    assert serial.counterexamples is not None and split.counterexamples is not None
    assert split.level == serial.level < 0.25  # V(0.5, 0) = 0.25: the equilibrium is outside


@pytest.mark.parametrize("share", [5e-5, 2e-3, 0.02])
def test_the_certified_share_of_the_box_matches_an_ellipsoids_volume(share):
    """``sublevel_fraction`` against the closed form: ``{x^T P x <= c}`` in 4 states has the
    volume ``pi^2 / 2 c^2 / sqrt(det P)``. A set of 5e-5 of the box holds about 10 of the first
    200,000 samples (30% error); the estimate keeps sampling until 1,000 lie in it."""
    import math
    from nlc.certificate import sublevel_fraction

    s = systems.make("cartpole", domain=[3.6, 2.4, 12, 12])
    gen = np.random.default_rng(0)
    M = gen.normal(size=(4, 4))
    D = np.diag(1 / np.asarray(s.domain.upper))  # an ellipsoid shaped like the box
    P = D @ (M @ M.T + 4 * np.eye(4)) @ D
    v = vnets.make("quadratic", 4, P=P.tolist()).double()
    Pv = torch.func.hessian(lambda z: v(z[None])[0])(torch.zeros(4, dtype=torch.float64)).detach().numpy() / 2
    box = float(np.prod(np.asarray(s.domain.upper) * 2))
    c = math.sqrt(share * box * math.sqrt(np.linalg.det(Pv)) * 2 / math.pi ** 2)
    bound = np.sqrt(c * np.diag(np.linalg.inv(Pv)))  # the ellipsoid's bounding box: inside the domain
    assert (bound < np.asarray(s.domain.upper)).all()
    frac, samples = sublevel_fraction(s, v, c)
    assert frac == pytest.approx(share, rel=0.1)
    assert (samples > 200_000) == (share * 200_000 < 1_000)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_a_flows_certified_share_is_the_ball_through_its_determinant(n):
    """``sublevel_fraction(..., inside=True)`` for a PolarNet: against the closed form of an
    ellipsoid (a scaling flow: the determinant is constant, so the estimate is exact), and
    against the uniform samples' count on a trained-looking random PolarNet."""
    import math
    from nlc.certificate import sublevel_fraction
    s = systems.make("nonpoly2" if n == 3 else "paper_eq12" if n == 2 else "cartpole")
    ks = [0.3, -0.2, 0.5, 0.1]
    v = scaling_polarnet(n, ks)
    x = torch.eye(n, dtype=torch.float64)
    with torch.no_grad():
        D = v.psi(x)
    d = D.diagonal()  # D's diagonal: Psi(e_i) = d_i e_i
    assert torch.allclose(D, torch.diag(d))
    h = torch.tensor(s.domain.upper, dtype=torch.float64)
    c = 0.25 * float((d * h).min()) ** 2  # the ellipsoid's half-axes sqrt(c) / d_i: inside the box
    ball = math.pi ** (n / 2) / math.gamma(n / 2 + 1) * c ** (n / 2)
    want = ball / float(d.prod()) / float((2 * h).prod())
    frac, samples = sublevel_fraction(s, v, c, inside=True)
    assert samples == 50_000 and frac == pytest.approx(want, rel=1e-12)
    mc, _ = sublevel_fraction(s, v, c)  # the uniform count agrees to its error
    assert mc == pytest.approx(want, rel=4 * math.sqrt((1 - want) / (want * 200_000)) + 0.03)
    torch.manual_seed(3)
    w = vnets.make("polarnet", n).double()
    for p in w.parameters():
        p.data += 0.2 * torch.randn_like(p)
    lo, hi = s.domain.tensors(torch.float64)
    edge = lo + (hi - lo) * torch.rand(20000, n, dtype=torch.float64)
    edge[torch.arange(20000), torch.randint(0, n, (20000,))] = hi[0]  # points of the faces x_i = h_i
    with torch.no_grad():
        c = 0.5 * float(torch.minimum(w(edge), w(-edge)).min())
    flow, _ = sublevel_fraction(s, w, c, inside=True)
    mc, hits = sublevel_fraction(s, w, c)
    assert flow == pytest.approx(mc, rel=4 / math.sqrt(mc * hits))


def test_a_flows_share_falls_back_to_samples_where_v_is_not_its_norm():
    # a subclass that changes V keeps psi_inverse_logdet: V(Psi^{-1}(z)) != ||z||^2 sends the
    # estimate back to the uniform count
    from nlc.certificate import sublevel_fraction

    class Doubled(vnets.PolarNet):
        def _forward(self, x):
            return 2 * super()._forward(x)

    s = systems.make("paper_eq12")
    v = Doubled(2).double()
    assert sublevel_fraction(s, v, 0.05, inside=True) == sublevel_fraction(s, v, 0.05)


@pytest.mark.parametrize("n", [2, 3, 6])
def test_the_ball_samples_are_uniform(n):
    # _ball_sample: inside the ball, the share within q r is q^n (to 4 binomial standard errors),
    # and every coordinate's mean is 0 and its variance r^2 / (n + 2)
    import math
    from nlc.certificate import _ball_sample
    k, r = 200_000, 1.7
    z = _ball_sample(k, n, r, torch.Generator().manual_seed(0))
    norm = z.norm(dim=-1)
    assert float(norm.max()) <= r * (1 + 1e-12)
    for q in (0.3, 0.6, 0.9):
        p = q ** n
        assert float((norm <= q * r).double().mean()) == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / k) + 1e-4)
    assert float(z.mean(0).abs().max()) <= 4 * r / math.sqrt(k)
    torch.testing.assert_close(z.var(0), torch.full((n,), r * r / (n + 2), dtype=torch.float64), rtol=0.02, atol=0)
