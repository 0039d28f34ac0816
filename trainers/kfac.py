"""K-FAC: Kronecker-factored natural-gradient optimiser (Martens & Grosse 2015), as ACKTR uses it (Wu et al. 2017).

For a linear layer s = W_bar a_bar (a_bar = [a, 1], the bias as an extra input column) the Fisher block of
vec(W_bar) is approximated by the Kronecker product of two small factors,

    F_l ~= A (x) G,    A = E[a_bar a_bar^T]  (in+1 x in+1),    G = E[g g^T]  (out x out),

with g = dL/ds of the Fisher loss (per-sample: the batch-mean gradient times the batch size). Both factors
are running averages (decay ``stat_decay``) of the statistics gathered while :meth:`KFAC.capture` is on.
The preconditioned gradient of a layer with gradient matrix D (out x in+1) is, with A = Q_A diag(d_A) Q_A^T
and G = Q_G diag(d_G) Q_G^T (eigendecompositions refreshed every ``Tf`` steps),

    V = Q_G [ (Q_G^T D Q_A) / (d_G d_A^T + damping) ] Q_A^T   =  unvec((A (x) G + damping I)^-1 vec(D))

(column-major vec), exactly the damped Kronecker inverse. LayerNorm gains and biases (y = x_hat gamma + beta)
get the damped diagonal Fisher, F_gamma = E[(g x_hat)^2], F_beta = E[g^2], from the same statistics pass;
any other parameter keeps its plain gradient. The step is then scaled so that the predicted KL stays below
``kl_clip``:  nu = min(1, sqrt(kl_clip / (lr^2 sum_l <V_l, D_l>))), and applied by SGD with momentum.

``clip_step`` (default on; off is the ACKTR reference optimiser): the momentum buffer b, i.e. the step
actually taken (lr b), is scaled down as well whenever its own predicted KL lr^2 <b, F b> (F the factored
Fisher) exceeds ``kl_clip``. Without it the momentum (0.9) adds up steps of 1x ... 10x the bound; on the merge
task the policy then collapsed to a single action within 10 updates.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn


class KFAC(torch.optim.Optimizer):
    """K-FAC over every ``nn.Linear`` of ``modules`` (other parameters: plain gradient).

    Defaults are the ACKTR reference values: lr 0.25, momentum 0.9, stat_decay 0.99, kl_clip 0.001,
    damping 1e-2, Ts 1 (statistics every step), Tf 10 (eigendecompositions every 10 steps); ``clip_step``
    (see the module docstring) is ours."""

    def __init__(self, modules: list[nn.Module], lr: float = 0.25, momentum: float = 0.9, stat_decay: float = 0.99,
                 kl_clip: float = 0.001, damping: float = 1e-2, Ts: int = 1, Tf: int = 10,
                 clip_step: bool = True) -> None:
        params = [p for m in modules for p in m.parameters()]
        super().__init__(params, dict(lr=lr, momentum=momentum))
        self.stat_decay, self.kl_clip, self.damping, self.Ts, self.Tf = stat_decay, kl_clip, damping, Ts, Tf
        self.clip_step = clip_step
        self.layers: list[nn.Linear] = [m for mod in modules for m in mod.modules() if isinstance(m, nn.Linear)]
        self.norms: list[nn.LayerNorm] = [m for mod in modules for m in mod.modules()
                                          if isinstance(m, nn.LayerNorm) and m.elementwise_affine]
        self.D: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # LayerNorm diagonal Fishers (gamma, beta)
        self._capturing = False
        self.steps = 0
        self.A: dict[int, torch.Tensor] = {}
        self.G: dict[int, torch.Tensor] = {}
        self._eig: dict[int, tuple] = {}
        for i, layer in enumerate(self.layers):
            layer.register_forward_hook(self._make_hook(i))
        for i, norm in enumerate(self.norms):
            norm.register_forward_hook(self._make_norm_hook(i))

    # ------------------------------------------------------------------ statistics

    @contextlib.contextmanager
    def capture(self):
        """Record A and G from the forward and backward passes run inside (the Fisher loss's)."""
        self._capturing = True
        try:
            yield
        finally:
            self._capturing = False

    @property
    def capture_due(self) -> bool:
        """Whether this step gathers statistics (every ``Ts`` steps)."""
        return self.steps % self.Ts == 0

    def _running(self, store: dict, i: int, value: torch.Tensor) -> None:
        if i not in store:
            store[i] = value.clone()
        else:
            store[i].mul_(self.stat_decay).add_(value, alpha=1 - self.stat_decay)

    def _make_hook(self, i: int):
        """Forward hook of layer i: A from its input; a gradient hook on its output gives G."""
        def on_grad(g: torch.Tensor) -> None:
            g = g.detach().reshape(-1, self.layers[i].out_features)
            g = g * g.shape[0]  # per-sample gradients of a batch-mean loss
            self._running(self.G, i, g.T @ g / g.shape[0])

        def hook(module, inputs, output):
            if not self._capturing:
                return
            a = inputs[0].detach().reshape(-1, module.in_features)
            a = torch.cat([a, torch.ones(a.shape[0], 1, dtype=a.dtype)], dim=1)
            self._running(self.A, i, a.T @ a / a.shape[0])
            if output.requires_grad:
                output.register_hook(on_grad)
        return hook

    def _make_norm_hook(self, i: int):
        """Forward hook of LayerNorm i: x_hat from its input; a gradient hook on its output gives F_gamma, F_beta."""
        def hook(module, inputs, output):
            if not self._capturing or not output.requires_grad:
                return
            x_hat = nn.functional.layer_norm(inputs[0].detach(), module.normalized_shape, eps=module.eps)
            d = module.weight.numel()
            x_hat = x_hat.reshape(-1, d)

            def on_grad(g: torch.Tensor) -> None:
                g = g.detach().reshape(-1, d) * x_hat.shape[0]
                f_gamma, f_beta = ((g * x_hat) ** 2).mean(0), (g * g).mean(0)
                if i not in self.D:
                    self.D[i] = (f_gamma.clone(), f_beta.clone())
                else:
                    for old, new in zip(self.D[i], (f_gamma, f_beta)):
                        old.mul_(self.stat_decay).add_(new, alpha=1 - self.stat_decay)

            output.register_hook(on_grad)
        return hook

    # ------------------------------------------------------------------ step

    def precondition(self, i: int, grad: torch.Tensor) -> torch.Tensor:
        """(A (x) G + damping I)^-1 applied to layer i's gradient matrix ``grad (out, in + 1)``."""
        if i not in self._eig or self.steps % self.Tf == 0:
            d_a, q_a = torch.linalg.eigh(self.A[i].double())
            d_g, q_g = torch.linalg.eigh(self.G[i].double())
            self._eig[i] = (d_a.clamp(min=0), q_a, d_g.clamp(min=0), q_g)
        d_a, q_a, d_g, q_g = self._eig[i]
        v = q_g.T @ grad.double() @ q_a
        v = v / (d_g[:, None] * d_a[None, :] + self.damping)
        return (q_g @ v @ q_a.T).to(grad.dtype)

    @torch.no_grad()
    def step(self, closure=None):
        lr = self.param_groups[0]["lr"]
        updates: dict[torch.Tensor, torch.Tensor] = {}
        for i, layer in enumerate(self.layers):
            if layer.weight.grad is None or i not in self.A:
                continue
            grad = torch.cat([layer.weight.grad, layer.bias.grad[:, None]], dim=1)
            nat = self.precondition(i, grad)
            updates[layer.weight], updates[layer.bias] = nat[:, :-1], nat[:, -1]
        for i, norm in enumerate(self.norms):
            if norm.weight.grad is None or i not in self.D:
                continue
            f_gamma, f_beta = self.D[i]
            updates[norm.weight] = norm.weight.grad / (f_gamma + self.damping)
            updates[norm.bias] = norm.bias.grad / (f_beta + self.damping)
        params = [p for g in self.param_groups for p in g["params"] if p.grad is not None]
        for p in params:
            updates.setdefault(p, p.grad)
        vg = sum(float((updates[p] * p.grad).sum()) for p in params) * lr * lr
        nu = min(1.0, (self.kl_clip / vg) ** 0.5) if vg > 0 else 1.0
        bufs = {}
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                d = updates[p] * nu
                state = self.state[p]
                buf = state.get("momentum_buffer")
                if buf is None:
                    buf = state["momentum_buffer"] = d.clone()
                else:
                    buf.mul_(group["momentum"]).add_(d)
                bufs[p] = buf
        if self.clip_step and bufs:  # the trust region on the step actually taken, momentum included
            kl = lr * lr * self.fisher_product(bufs)
            if kl > self.kl_clip:
                scale = (self.kl_clip / kl) ** 0.5
                for buf in bufs.values():
                    buf.mul_(scale)
        for p, buf in bufs.items():
            p.add_(buf, alpha=-lr)
        self.steps += 1

    @torch.no_grad()
    def fisher_product(self, vectors: dict) -> float:
        """sum_l <v_l, F_l v_l> under the factored Fisher (Linear: vec(G V A); LayerNorm: diagonal; other
        parameters: identity) for ``vectors`` keyed by parameter."""
        total = 0.0
        done = set()
        for i, layer in enumerate(self.layers):
            if layer.weight in vectors and i in self.A:
                v = torch.cat([vectors[layer.weight], vectors[layer.bias][:, None]], dim=1).double()
                total += float((v * (self.G[i].double() @ v @ self.A[i].double())).sum())
                done |= {layer.weight, layer.bias}
        for i, norm in enumerate(self.norms):
            if norm.weight in vectors and i in self.D:
                f_gamma, f_beta = self.D[i]
                total += float((vectors[norm.weight] ** 2 * f_gamma).sum() + (vectors[norm.bias] ** 2 * f_beta).sum())
                done |= {norm.weight, norm.bias}
        total += sum(float((v * v).sum()) for p, v in vectors.items() if p not in done)
        return total

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict:
        d = super().state_dict()
        d["kfac"] = {"steps": self.steps, "A": dict(self.A), "G": dict(self.G), "eig": dict(self._eig),
                     "D": dict(self.D)}
        return d

    def load_state_dict(self, state_dict: dict) -> None:
        state_dict = dict(state_dict)
        k = state_dict.pop("kfac")
        super().load_state_dict(state_dict)
        self.steps = k["steps"]
        self.A, self.G, self._eig, self.D = dict(k["A"]), dict(k["G"]), dict(k["eig"]), dict(k["D"])
