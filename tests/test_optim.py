"""nlc.optim's Adam and SGD against torch.optim's foreach implementations: bitwise the same
parameters after every step, and checkpoints that load across the two; its gradient clipping
against torch.nn.utils.clip_grad_norm_ and its group norms against float64 sums."""
import pytest
import torch

from nlc.optim import SGD, Adam, clip_grad_norm, grad_norms


def _nets(dtype, seed=0):
    torch.manual_seed(seed)
    v = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1)).to(dtype)
    u = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)).to(dtype)
    u[2].bias.requires_grad_(False)  # a parameter without a gradient: no state, no update
    return v, u


def _groups(v, u, settings=None):
    settings = settings or {}
    return [{"params": list(v.parameters()), **settings.get("v", {})},
            {"params": [p for p in u.parameters() if p.requires_grad], **settings.get("u", {})}]


def _loss(v, u, x):
    return (v(x) ** 2).mean() + (torch.tanh(u(x)) ** 3).sum(-1).mean()


def _step(opt, v, u, x):
    opt.zero_grad(set_to_none=True)
    _loss(v, u, x).backward()
    opt.step()


def _same(a, b):
    return all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


SETTINGS = [
    ("adam", {"v": {"lr": 1e-3}, "u": {"lr": 2e-3}}, {}),
    ("adam", {"v": {"lr": 5e-4, "weight_decay": 1e-5}, "u": {"lr": 2e-3, "weight_decay": 1e-5}}, {}),
    ("adam", {"v": {"lr": 3e-2}}, {"betas": (0.5, 0.9), "eps": 1e-6}),
    ("sgd", {"v": {"lr": 0.05}, "u": {"lr": 0.01}}, {}),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind,groups,options", SETTINGS)
def test_every_step_is_bitwise_torch_optims(kind, groups, options, dtype):
    ours_v, ours_u = _nets(dtype)
    ref_v, ref_u = _nets(dtype)
    mine = (Adam if kind == "adam" else SGD)(_groups(ours_v, ours_u, groups), **options)
    cls = torch.optim.Adam if kind == "adam" else torch.optim.SGD
    ref = cls(_groups(ref_v, ref_u, groups), foreach=True, **options)
    gen = torch.Generator().manual_seed(1)
    for k in range(60):
        x = torch.randn(64, 3, generator=gen, dtype=dtype)
        if k == 30:  # a schedule changes the learning rates between steps
            for g, h in zip(mine.param_groups, ref.param_groups):
                g["lr"] = h["lr"] = g["lr"] * 0.3
        _step(mine, ours_v, ours_u, x)
        _step(ref, ref_v, ref_u, x)
        assert _same(ours_v, ref_v) and _same(ours_u, ref_u), f"step {k}"
    assert not _same(ours_v, _nets(dtype)[0])  # it trained
    if kind == "adam":
        assert len(mine._flats) == len(mine.param_groups)  # the flat update is what was compared


def test_a_parameter_without_a_gradient_for_a_step_keeps_adam_bitwise_torchs():
    """A parameter whose gradient is None for one step falls behind the others' step count: the
    update goes on per tensor from then on, still as torch.optim does it."""
    ours_v, ours_u = _nets(torch.float32)
    ref_v, ref_u = _nets(torch.float32)
    mine, ref = Adam(_groups(ours_v, ours_u)), torch.optim.Adam(_groups(ref_v, ref_u), foreach=True)
    gen = torch.Generator().manual_seed(4)
    for k in range(30):
        x = torch.randn(32, 3, generator=gen)
        for opt, v, u in ((mine, ours_v, ours_u), (ref, ref_v, ref_u)):
            opt.zero_grad(set_to_none=True)
            _loss(v, u, x).backward()
            if k == 10:
                v[0].bias.grad = None
            opt.step()
        assert _same(ours_v, ref_v) and _same(ours_u, ref_u), f"step {k}"
    assert 0 not in mine._flats  # the first group's step counts differ now


@pytest.mark.parametrize("direction", ["ours_to_torch", "torch_to_ours"])
def test_a_checkpoint_loads_across_and_the_run_goes_on_bitwise(direction, tmp_path):
    dtype = torch.float32
    groups = {"v": {"lr": 1e-3}, "u": {"lr": 2e-3}}
    a_v, a_u = _nets(dtype)
    ours = direction == "ours_to_torch"
    a = Adam(_groups(a_v, a_u, groups)) if ours else torch.optim.Adam(_groups(a_v, a_u, groups), foreach=True)
    gen = torch.Generator().manual_seed(2)
    xs = [torch.randn(64, 3, generator=gen, dtype=dtype) for _ in range(20)]
    for x in xs[:10]:
        _step(a, a_v, a_u, x)
    torch.save({"opt": a.state_dict(), "v": a_v.state_dict(), "u": a_u.state_dict()}, tmp_path / "ckpt.pt")
    saved = torch.load(tmp_path / "ckpt.pt")
    b_v, b_u = _nets(dtype, seed=5)
    b_v.load_state_dict(saved["v"])
    b_u.load_state_dict(saved["u"])
    b = torch.optim.Adam(_groups(b_v, b_u, groups), foreach=True) if ours else Adam(_groups(b_v, b_u, groups))
    b.load_state_dict(saved["opt"])
    for x in xs[10:]:
        _step(a, a_v, a_u, x)
        _step(b, b_v, b_u, x)
    assert _same(a_v, b_v) and _same(a_u, b_u)
    assert set(a.state_dict()["state"]) == set(b.state_dict()["state"])


def test_bad_options_are_one_clear_error():
    v, _ = _nets(torch.float32)
    with pytest.raises(ValueError, match="invalid learning rate"):
        Adam(v.parameters(), lr=-1.0)
    with pytest.raises(ValueError, match="invalid betas"):
        Adam(v.parameters(), betas=(1.0, 0.9))
    with pytest.raises(TypeError, match="momentum"):
        SGD(v.parameters(), lr=0.1, momentum=0.9)
    with pytest.raises(ValueError, match="empty parameter list"):
        Adam([])
    with pytest.raises(ValueError, match="other parameter groups"):
        Adam(v.parameters()).load_state_dict(Adam(_groups(*_nets(torch.float32))).state_dict())


def _with_grads(dtype, scale, seed=0):
    v, u = _nets(dtype, seed)
    gen = torch.Generator().manual_seed(seed + 5)
    for p in [*v.parameters(), *u.parameters()]:
        if p.requires_grad:
            p.grad = scale * torch.randn(p.shape, generator=gen, dtype=torch.float64).to(dtype)
    return v, u


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [1e-4, 0.05, 3.0, 1e3])  # below and above max_norm = 1
def test_clipping_is_bitwise_torchs_and_returns_each_groups_norm(dtype, scale):
    ours_v, ours_u = _with_grads(dtype, scale)
    ref_v, ref_u = _with_grads(dtype, scale)
    exact = [sum(float((p.grad.double() ** 2).sum()) for p in m.parameters() if p.grad is not None) ** 0.5
             for m in (ours_v, ours_u)]
    norms = clip_grad_norm((list(ours_v.parameters()), list(ours_u.parameters())), 1.0)
    total = torch.nn.utils.clip_grad_norm_([*ref_v.parameters(), *ref_u.parameters()], 1.0)
    for p, q in zip([*ours_v.parameters(), *ours_u.parameters()], [*ref_v.parameters(), *ref_u.parameters()]):
        assert (p.grad is None) == (q.grad is None)
        assert p.grad is None or torch.equal(p.grad, q.grad)
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    assert norms == pytest.approx(exact, rel=tol)
    assert (norms[0] ** 2 + norms[1] ** 2) ** 0.5 == pytest.approx(float(total), rel=tol)
    clipped = sum(float((p.grad.double() ** 2).sum()) for m in (ours_v, ours_u) for p in m.parameters()
                  if p.grad is not None) ** 0.5
    assert clipped == pytest.approx(min(sum(e * e for e in exact) ** 0.5, 1.0), rel=1e-5)


def test_group_norms_without_gradients_and_with_mixed_dtypes():
    v, u = _with_grads(torch.float32, 2.0)
    assert grad_norms(([], [p for p in u.parameters() if p.grad is None])) == [0.0, 0.0]
    assert clip_grad_norm(([],), 1.0) == [0.0]
    w = torch.nn.Linear(3, 2).double()
    w.weight.grad = torch.full_like(w.weight, 3.0)
    norms = clip_grad_norm((list(v.parameters()), [w.weight]), 0.5)  # float32 and float64 together
    assert norms[1] == pytest.approx(54 ** 0.5)  # six entries of 3
    total = sum(float((p.grad.double() ** 2).sum()) for p in [*v.parameters(), w.weight]) ** 0.5
    assert total == pytest.approx(0.5, rel=1e-5)
