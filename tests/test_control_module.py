"""Controls as torch modules (mpmtorch.control.ControlModule): learnable control tensors are nn.Parameters, base
values buffers; .parameters() feeds an optimizer that changes what the control does, .to() moves what the control
uses, state_dict() / load_state_dict() and deepcopy round-trip, and the module acts as the control in a rollout."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from mpmtorch import Controls, FControl, Grid, MaterialControl, Particles, Simulator
from mpmtorch.control import ControlModule, MassControl

f64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")
SIM = Simulator(Grid.square(16), dt=5e-4, gravity=(0.0, -9.8), dt_policy="ignore")


def body(n=30):
    gen = torch.Generator().manual_seed(0)
    x = 0.5 + 0.1 * (2 * torch.rand(n, 2, dtype=f64, generator=gen) - 1)
    return Particles.uniform(x, density=1.0, vol_per_particle=1e-3, E=300.0, nu=0.3)


def controls(p, seed=0):
    gen = torch.Generator().manual_seed(seed)
    f = FControl({0: (0.02 * torch.randn(p.n, 2, 2, dtype=f64, generator=gen)).requires_grad_(),
                  5: torch.zeros(p.n, 2, 2, dtype=f64, requires_grad=True)}, "add")
    m = MaterialControl(p.E, p.nu, {3: (0.1 * torch.randn(p.n, 2, dtype=f64, generator=gen)).requires_grad_()})
    w = MassControl(p.mass, {0: (0.1 * torch.randn(p.n, dtype=f64, generator=gen)).requires_grad_()})
    return Controls([f, m, w])


def test_parameters_buffers_and_state_dict_names():
    p = body()
    c = controls(p)
    mod = c.as_module()
    assert isinstance(mod, nn.Module)
    params = list(mod.parameters())
    assert len(params) == 4 and all(isinstance(t, nn.Parameter) for t in params)
    # The control now holds the very parameters (so an optimizer over the module changes the control).
    assert {id(t) for t in params} == {id(t) for t in c.parameters()}
    keys = set(mod.state_dict())
    assert {"items.F.controls_0", "items.F.controls_5", "items.material.controls_3", "items.material.E0",
            "items.material.nu0", "items.mass.controls_0", "items.mass.mass0"} <= keys


def test_optimizer_over_module_parameters_changes_the_rollout():
    p = body()
    mod = ControlModule(controls(p))
    target = torch.tensor([0.6, 0.4], dtype=f64)

    def loss():
        return (SIM.rollout(p, 10, mod).final.x - target).square().sum()

    opt = torch.optim.SGD(mod.parameters(), lr=1e-2)
    before = float(loss().detach())
    for _ in range(3):
        opt.zero_grad()
        loss().backward()
        opt.step()
    assert float(loss().detach()) < before


def test_to_moves_what_the_control_uses():
    p = body()
    c = controls(p)
    mod = c.as_module().to(torch.float32)
    assert all(t.dtype == torch.float32 for t in mod.parameters())
    assert all(t.dtype == torch.float32 for t in mod.buffers())
    # The control reads the converted tensors: a float32 rollout runs with it.
    assert c["material"].E0.dtype == torch.float32 and c["F"].controls[0].dtype == torch.float32
    final = SIM.rollout(p.to(torch.float32), 6, mod).final
    assert final.x.dtype == torch.float32 and bool(torch.isfinite(final.x).all())


def test_state_dict_round_trip_and_deepcopy():
    p = body()
    src = controls(p, seed=1).as_module()
    dst = controls(p, seed=2).as_module()
    x_src = SIM.rollout(p, 8, src).final.x
    assert not torch.equal(SIM.rollout(p, 8, dst).final.x, x_src)
    dst.load_state_dict(src.state_dict())
    assert torch.equal(SIM.rollout(p, 8, dst).final.x, x_src)
    twin = copy.deepcopy(src)
    with torch.no_grad():
        for t in twin.parameters():
            t.add_(0.01)
    assert torch.equal(SIM.rollout(p, 8, src).final.x, x_src)  # the original is untouched
    assert not torch.equal(SIM.rollout(p, 8, twin).final.x, x_src)


def test_a_user_module_holding_a_control():
    """A control module inside a user's module: its parameters are the user's."""
    p = body()

    class Policy(nn.Module):
        def __init__(self):
            super().__init__()
            self.controls = FControl.every(4, 12, p.n, dtype=f64).as_module()
            self.scale = nn.Parameter(torch.tensor(1.0, dtype=f64))

    pol = Policy()
    assert len(list(pol.parameters())) == 4
    assert set(pol.state_dict()) == {"scale", "controls.controls_0", "controls.controls_4", "controls.controls_8"}
