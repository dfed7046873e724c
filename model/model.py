"""The MFTraj network (paper section 3) in plain PyTorch: behavior, position, interaction, decoder.

Owns the network and its training loss only; it reads one batch dict of tensors (the layout of
``mftraj.model.reader``) and never the files, the metrics or the future (``fut`` is read by
:meth:`MFTraj.loss` alone). Absent agents (``agent_mask`` false) and hidden steps (``mask`` false)
never reach a result: their inputs are zeroed, recurrent states skip them, sums leave them out.

Usage::

    model = MFTraj(ModelConfig())
    out = model(batch)                    # {"pred": [B, K, F, 2], "prob": [B, K], "kl": [], "recon": []}
    loss, parts = model.loss(batch, out)  # smooth-L1 + kl_weight * kl + recon_weight * recon (+ score CE, K > 1)

With ``n_modes`` K > 1 the decoder gives K trajectories and a score head (an MLP on the target's
context, or with ``score_input="modes"`` on the context and each mode's trajectory without gradient;
softmax over K) their probabilities; the loss is winner-takes-all, plus (``anchor_weight``, default 1)
mode 0 regressed on every sample as K = 1's one mode is (``docs/samples.md``); with ``anchor="dedicated"``
mode 0 is a K = 1 network's one trajectory, trained by that term alone, and the other K - 1 modes
and the scores are heads on its context without gradient (the same network as the K = 1 model of
the seed, bit for bit: ``tests/test_demo.py``). With
``score_target="mixture"`` a third head gives each mode's final point a Laplace scale (``scale``), and
the scores are trained by that mixture's likelihood of the true final point instead of a cross-entropy.
K = 1 builds no score head, so its parameters, their creation order (the RNG draws) and its loss
are those of the single-trajectory network; its ``prob`` is a constant 1.

Choices the paper leaves open, as decided here (each a field of :class:`ModelConfig` where it can
vary): the VRNN's outputs fed to the GRU are ``phi_z(z_t) || h_t``; its ELBO (KL plus a unit-variance
Gaussian reconstruction of the 18 features) is per agent, summed over visible steps and averaged over
present agents, and enters the loss with small weights; p_ij is the difference of the two agents'
positions in the target frame (``hist``) at each one's last visible step, which at t equals
``rel_i - rel_j``; each GCN layer is followed by a LayerNorm (as CGCNN follows its gated
convolution by a BatchNorm; ``gcn_norm``); the Linformer layer is a standard post-norm block
(attention from the target, then a feed-forward), with its agent-axis projections sized by
``max_agents``; the decoder adds its input back, ``O + F(F(O))``.

Cost follows the work, not the padding (``bench/breakdown.py``): the encoders and the GCN run on
the present agents of a batch only (:class:`Graph`), and the GCN's gated messages run over the real
edges (every ordered pair of present agents in a sample) in blocks, recomputed in the backward,
instead of a padded [B, A, A, 2D] pair tensor whose size grew with the largest scene of the batch;
as p_ij = pos_i - pos_j, its share of r_ij W is a per-node product too, so an edge costs a sum and
the gate. The recurrent encoders run over each agent's visible steps only (:class:`Visible`): the
LSTM in one call over the whole sequence, the behavior GRU in one call over the visible steps' rows
(a PackedSequence), the VRNN dropping an agent after its last step and computing its prior and
decoder (which never feed its state) after the loop, over all steps at once.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F
from torch import nn

from ..config import ABLATIONS, ModelConfig  # noqa: F401  (re-exported: the network and its config)
from ..pipeline.schema import InputError


ENCODER_CHUNK = 512  # agents per block of the recurrent encoders: their temporaries stay a few MB
MIN_SCALE = 0.01  # m, the floor of a mode's Laplace scale (score_target "mixture"): a finite likelihood


class WindowMismatch(InputError):
    """A batch whose history length is not the one the model was built for: data preprocessed with
    other windows than its run's (the user's input, not a bug)."""


class Visible:
    """Each agent's visible steps moved to the front, in time order (m [N, H], the agents' step masks).

    A recurrent encoder that skips an agent's hidden steps (its state unchanged there) is the same
    encoder run over that agent's visible steps alone. In that form the LSTM and the behavior GRU run
    over whole sequences in one call each (the GRU over the visible steps' rows only, packed), and
    the VRNN's loop drops an agent after its last visible step, instead of masking a state update of
    every agent at every step (a quarter of the (agent, step) slots of Argoverse are hidden).
    """

    def __init__(self, m: torch.Tensor):
        n, steps = m.shape
        self.length = m.sum(1)  # [N] visible steps per agent
        self.order = torch.argsort((~m).to(torch.uint8), dim=1, stable=True)  # [N, H] visible steps first
        self.rank = torch.argsort(self.length, descending=True, stable=True)  # agents, longest first
        at = self.length[self.rank][None] > torch.arange(steps, device=m.device)[:, None]  # [H, N]
        self.active = [int(c) for c in at.sum(1).tolist() if c]  # agents still running at each step
        step, r = at.nonzero().unbind(1)  # (t, agent) of every t-th visible step: t-major, longest agents first
        self.step, self.slot = step, self.rank[r]  # slot: the agent's row in m

    def left(self, x: torch.Tensor) -> torch.Tensor:
        """[N, H, C] -> [N, H, C], the visible steps first (the hidden ones after, as they were: zeros)."""
        return x.gather(1, self.order[..., None].expand_as(x))

    def last(self, seq: torch.Tensor) -> torch.Tensor:
        """[S, N, D] time-major outputs over :meth:`left`'s steps -> each agent's at its last visible step, zeros if none."""
        at = (self.length - 1).clamp(min=0)[None, :, None].expand(1, -1, seq.shape[-1])
        return torch.where((self.length > 0)[:, None], seq.gather(0, at)[0], 0.0)


class VRNN(nn.Module):
    """Variational RNN (Chung et al. 2015) over one agent's behavior features.

    Only the posterior, phi_z and the GRU cell carry the state from step to step; phi_x, the prior,
    the decoder and the ELBO terms run once over every visible step of every agent (step-major rows,
    ``Visible.step`` / ``Visible.slot``), outside the loop: fewer, larger products, the same values.
    """

    def __init__(self, x_dim: int, h_dim: int, z_dim: int):
        super().__init__()
        self.h_dim = h_dim
        self.phi_x = nn.Sequential(nn.Linear(x_dim, h_dim), nn.ReLU(), nn.Linear(h_dim, h_dim), nn.ReLU())
        self.phi_z = nn.Sequential(nn.Linear(z_dim, h_dim), nn.ReLU())
        self.prior = nn.Sequential(nn.Linear(h_dim, h_dim), nn.ReLU())
        self.prior_mean, self.prior_std = nn.Linear(h_dim, z_dim), nn.Linear(h_dim, z_dim)
        self.enc = nn.Sequential(nn.Linear(2 * h_dim, h_dim), nn.ReLU())
        self.enc_mean, self.enc_std = nn.Linear(h_dim, z_dim), nn.Linear(h_dim, z_dim)
        self.dec = nn.Sequential(nn.Linear(2 * h_dim, h_dim), nn.ReLU(), nn.Linear(h_dim, x_dim))
        self.rnn = nn.GRUCell(2 * h_dim, h_dim)

    def forward(self, x: torch.Tensor, vis: Visible, losses: bool = True):
        """x [N, H, X] (``vis.left`` of the features) -> outputs phi_z(z_t) || h_t [P, 2h], one row per
        visible step (step-major: ``vis.step`` / ``vis.slot``, a PackedSequence's layout), KL [N],
        reconstruction NLL [N]; sums over visible steps.

        ``losses=False`` (inference) skips the prior and the decoder, which only the KL and the
        reconstruction read: the outputs are the same, KL and NLL are zeros.
        """
        n, hd = x.shape[0], self.h_dim
        zero = x.new_zeros(n, dtype=torch.float32)
        if not vis.active:
            return x.new_zeros(0, 2 * hd), zero, zero
        xs = x[vis.slot, vis.step]  # [P, X] every visible step, step-major (step t: rows of the first active[t] agents)
        px_all = self.phi_x(xs)  # phi_x does not read the state: every step at once
        zd = self.enc_mean.out_features
        w_q = torch.cat([self.enc_mean.weight, self.enc_std.weight])  # the posterior's mean and scale in one product
        b_q = torch.cat([self.enc_mean.bias, self.enc_std.bias])
        h = x.new_zeros(n, hd)
        hs, qs, pzs, hns = [], [], [], []
        row = 0
        for a in vis.active:  # the agents still running are the first a (longest first)
            h, px = h[:a], px_all[row : row + a]
            row += a
            q = F.linear(self.enc(torch.cat([px, h], -1)), w_q, b_q)
            z = q[:, :zd]  # the posterior mean in eval (x_t is an input there too)
            if losses and self.training:  # reparameterised sample
                q_sd = F.softplus(q[:, zd:]) + 1e-4
                z = z + q_sd * torch.randn_like(q_sd)
            pz = self.phi_z(z)
            if losses:
                hs.append(h)
                qs.append(q)
            h = self.rnn(torch.cat([px, pz], -1), h)
            pzs.append(pz)
            hns.append(h)
        pz = torch.cat(pzs)  # [P, h]
        out = torch.cat([pz, torch.cat(hns).to(pz.dtype)], -1)  # [P, 2h]
        if not losses:
            return out, zero, zero
        # the prior and the decoder read the state but never feed it: all steps in one product each, after the loop
        h, q = torch.cat(hs), torch.cat(qs)  # [P, h] the state before each step, [P, 2z]
        q_mu, q_sd = q[:, :zd].float(), (F.softplus(q[:, zd:]) + 1e-4).float()
        pr = self.prior(h)
        p_mu, p_sd = self.prior_mean(pr).float(), (F.softplus(self.prior_std(pr)) + 1e-4).float()
        x_hat = self.dec(torch.cat([pz, h], -1))
        kl = (torch.log(p_sd / q_sd) + (q_sd**2 + (q_mu - p_mu) ** 2) / (2 * p_sd**2) - 0.5).sum(-1)  # [P]
        nll = 0.5 * ((x_hat.float() - xs.float()) ** 2).sum(-1)
        return out, zero.index_add(0, vis.slot, kl), zero.index_add(0, vis.slot, nll)


class BehaviorEncoder(nn.Module):
    """O_behavior = GRU(VRNN(features)), one vector per agent."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.vrnn = VRNN(cfg.feat_dim, cfg.vrnn_hidden, cfg.vrnn_latent)
        self.gru = nn.GRUCell(2 * cfg.vrnn_hidden, cfg.d_behavior)
        self.d = cfg.d_behavior

    def forward(self, feat: torch.Tensor, vis: Visible, losses: bool = True):
        """feat [N, H, X] (hidden steps zero), vis: the agents' :class:`Visible` -> O_behavior [N, D], KL [N], NLL [N]."""
        o, kl, nll = self.vrnn(vis.left(feat), vis, losses)  # [P, 2h], step-major
        out = o.new_zeros(feat.shape[0], self.d)
        if not vis.active:
            return out, kl, nll
        # the rows are a PackedSequence's data (agents longest first, vis.active per step): the GRU
        # runs over the visible steps only, and its final state is each agent's at its last one
        g, sizes = self.gru, torch.tensor(vis.active)  # batch sizes stay on the CPU, as torch asks
        _, h = torch.gru(o, sizes, o.new_zeros(1, vis.active[0], self.d),
                         (g.weight_ih, g.weight_hh, g.bias_ih, g.bias_hh), True, 1, 0.0, self.training, False)
        return out.index_copy(0, vis.rank[: vis.active[0]], h[0].to(out.dtype)), kl, nll


class PositionEncoder(nn.Module):
    """O_position: a two-layer LSTM shared by all agents over per-step position vectors."""

    def __init__(self, in_dim: int, d: int):
        super().__init__()
        self.lstm = nn.LSTM(in_dim, d, num_layers=2)
        self.d = d

    def forward(self, x: torch.Tensor, vis: Visible) -> torch.Tensor:
        """x [N, H, C] (hidden steps zero), vis: the agents' :class:`Visible` -> the top layer's state
        after each agent's last visible step [N, D] (hidden steps never update it)."""
        seq, _ = self.lstm(vis.left(x).transpose(0, 1))  # [H, N, D]; steps past an agent's length unread
        return vis.last(seq)


EDGE_CHUNK = 1024  # edges per block of the gated messages: [1024, 2D] temporaries stay in cache


class _GatedMessages(torch.autograd.Function):
    """sum_j sigmoid(g_ij) * softplus(h_ij) per receiving node, [g_ij | h_ij] = a_i + b_j.

    Runs over the real edges in blocks of ``EDGE_CHUNK`` and recomputes them in the backward, so
    memory and time follow the number of edges: no [E, 2D] (let alone padded [B, A, A, 2D])
    tensor is kept, which at batch 128 was hundreds of MB mapped and unmapped on every step.
    """

    @staticmethod
    def forward(ctx, a, b, src, dst):  # a, b [N, 2D], src/dst [E]
        with torch.autocast(a.device.type, enabled=False):
            dt = torch.promote_types(a.dtype, torch.float32)  # bf16/fp16 in, float32 sums
            a32, b32 = a.to(dt), b.to(dt)
            d = a.shape[1] // 2
            out = a32.new_zeros(a.shape[0], d)
            for s in range(0, src.shape[0], EDGE_CHUNK):
                i, j = src[s : s + EDGE_CHUNK], dst[s : s + EDGE_CHUNK]
                g, h = (a32[i] + b32[j]).split(d, -1)
                out.index_add_(0, i, torch.sigmoid(g) * F.softplus(h))
        ctx.save_for_backward(a, b, src, dst)
        return out.to(a.dtype)

    @staticmethod
    def backward(ctx, grad):
        a, b, src, dst = ctx.saved_tensors
        with torch.autocast(a.device.type, enabled=False):
            dt = torch.promote_types(a.dtype, torch.float32)
            a32, b32, g32 = a.to(dt), b.to(dt), grad.to(dt)
            d = a.shape[1] // 2
            da, db = torch.zeros_like(a32), torch.zeros_like(b32)
            for s in range(0, src.shape[0], EDGE_CHUNK):
                i, j = src[s : s + EDGE_CHUNK], dst[s : s + EDGE_CHUNK]
                g, h = (a32[i] + b32[j]).split(d, -1)
                sg, go = torch.sigmoid(g), g32[i]
                # d/dg sigmoid(g) softplus(h) = sg (1 - sg) softplus(h); d/dh = sg sigmoid(h)
                de = torch.cat([go * sg * (1 - sg) * F.softplus(h), go * sg * torch.sigmoid(h)], -1)
                da.index_add_(0, i, de)
                db.index_add_(0, j, de)
        return da.to(a.dtype), db.to(b.dtype), None, None


class Graph:
    """The interaction graph of a batch: its present agents as nodes, every ordered pair of them in a scene as an edge.

    ``node`` [N] indexes the flattened [B * A] agent slots (present ones, in slot order), ``scene``
    [N] the sample of each node, ``src`` / ``dst`` [E] the receiving node i and the sending node j
    of each edge (i != j, same sample), sorted by i. The modules compute on the N present agents
    only, so absent slots (the padding of a batch) cost nothing.
    """

    def __init__(self, agent_mask: torch.Tensor):
        b, a = agent_mask.shape
        self.shape = (b, a)
        self.node = agent_mask.reshape(-1).nonzero()[:, 0]  # [N]
        self.scene = torch.div(self.node, a, rounding_mode="floor")
        slot = torch.full((b * a,), -1, dtype=torch.long, device=agent_mask.device)
        slot[self.node] = torch.arange(len(self.node), device=agent_mask.device)
        pair = agent_mask[:, :, None] & agent_mask[:, None] & ~torch.eye(a, dtype=torch.bool, device=agent_mask.device)
        bb, ii, jj = pair.nonzero().unbind(1)  # row-major: sorted by (sample, i, j)
        self.src, self.dst = slot[bb * a + ii], slot[bb * a + jj]

    def nodes(self, x: torch.Tensor) -> torch.Tensor:
        """[B, A, ...] -> [N, ...], the present agents."""
        return x.reshape(-1, *x.shape[2:])[self.node]

    def padded(self, x: torch.Tensor) -> torch.Tensor:
        """[N, ...] -> [B, A, ...], zeros in the absent slots."""
        b, a = self.shape
        out = x.new_zeros(b * a, *x.shape[1:]).index_copy(0, self.node, x)
        return out.view(b, a, *x.shape[1:])


class AdaptiveGCNLayer(nn.Module):
    """z_i += sum_{j != i present} sigmoid(r_ij W_g + b_g) * softplus(r_ij W_h + b_h), r_ij = z_i||z_j||p_ij."""

    def __init__(self, d: int, norm: bool):
        super().__init__()
        self.lin = nn.Linear(2 * d + 2, 2 * d)  # W_g and W_h stacked along the output
        self.norm = nn.LayerNorm(d) if norm else nn.Identity()
        self.d = d

    def forward(self, z: torch.Tensor, pos: torch.Tensor, graph: Graph) -> torch.Tensor:
        """z [N, D] (the present agents), pos [N, 2] (each one's position; p_ij = pos_i - pos_j) -> [N, D]."""
        # r_ij W = z_i W_i + z_j W_j + (pos_i - pos_j) W_p: all per node, so per edge only a sum and
        # the gate (no [E, 2] x [2, 2D] product per edge, forward or backward)
        w, d = self.lin.weight, self.d
        q = F.linear(pos.to(z.dtype), w[:, 2 * d :])  # [N, 2D]
        zi = F.linear(z, w[:, :d], self.lin.bias) + q  # [N, 2D]
        zj = F.linear(z, w[:, d : 2 * d]) - q  # [N, 2D]
        return self.norm(z + _GatedMessages.apply(zi, zj, graph.src, graph.dst))


class MeanGCNLayer(nn.Module):
    """Ablation E, a standard GCN layer: z_i += ReLU(W mean_{j present} z_j + b), no gate, no edges."""

    def __init__(self, d: int, norm: bool):
        super().__init__()
        self.lin = nn.Linear(d, d)
        self.norm = nn.LayerNorm(d) if norm else nn.Identity()

    def forward(self, z: torch.Tensor, pos: torch.Tensor, graph: Graph) -> torch.Tensor:
        """As :class:`AdaptiveGCNLayer` (``pos`` unread); the mean runs over the present agents, i itself included (A + I)."""
        b = graph.shape[0]
        total = z.new_zeros(b, z.shape[1]).index_add(0, graph.scene, z)  # per sample, i itself included
        count = torch.bincount(graph.scene, minlength=b).clamp(min=1).to(z.dtype)
        mean = (total / count[:, None])[graph.scene]  # [N, D], fixed weights (no gate, no p_ij)
        return self.norm(z + F.relu(self.lin(mean)))


class LinformerLayer(nn.Module):
    """Linformer attention (Wang et al. 2020) from the target to all agents, then a feed-forward."""

    def __init__(self, d: int, n_heads: int, k: int, max_agents: int, d_ff: int):
        super().__init__()
        self.q, self.kv, self.out = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)
        self.proj_k = nn.Linear(max_agents, k, bias=False)  # E: agents -> k
        self.proj_v = nn.Linear(max_agents, k, bias=False)  # F: agents -> k
        self.ff = nn.Sequential(nn.Linear(d, d_ff), nn.ReLU(), nn.Linear(d_ff, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.h, self.n = n_heads, max_agents

    def forward(self, z: torch.Tensor, agent_mask: torch.Tensor) -> torch.Tensor:
        """z [B, A, D] (slot 0 the target), agent_mask [B, A] -> context of the target [B, D]."""
        b, a, d = z.shape
        if a > self.n:
            raise ValueError(f"model: {a} agent slots exceed max_agents={self.n}")
        kv = self.kv(z) * agent_mask[..., None].to(z.dtype)  # padding agents out before the projection
        kv = F.pad(kv, (0, 0, 0, self.n - a))  # [B, n, 2D], fixed length so A never changes the sums
        k, v = kv.split(d, -1)
        k = self.proj_k(k.transpose(1, 2)).transpose(1, 2)  # [B, k, D]
        v = self.proj_v(v.transpose(1, 2)).transpose(1, 2)  # [B, k, D]
        q = self.q(z[:, :1]).view(b, 1, self.h, -1).transpose(1, 2)  # [B, h, 1, dh]
        k = k.reshape(b, -1, self.h, d // self.h).transpose(1, 2)  # [B, h, k, dh]
        v = v.reshape(b, -1, self.h, d // self.h).transpose(1, 2)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // self.h), -1)  # [B, h, 1, k]
        x = self.norm1(z[:, 0] + self.out((att @ v).transpose(1, 2).reshape(b, d)))  # [B, D]
        return self.norm2(x + self.ff(x))


class ResidualDecoder(nn.Module):
    """Y = Linear(O + F(F(O))), F = ReLU(GroupNorm(Linear)); K * F * 2 future positions."""

    def __init__(self, d: int, groups: int, n_modes: int, future_steps: int):
        super().__init__()
        self.f = nn.Sequential(
            nn.Linear(d, d),
            nn.GroupNorm(groups, d),
            nn.ReLU(),
            nn.Linear(d, d),
            nn.GroupNorm(groups, d),
            nn.ReLU(),
        )
        self.proj = nn.Linear(d, n_modes * future_steps * 2)
        self.k, self.t = n_modes, future_steps

    def forward(self, o: torch.Tensor) -> torch.Tensor:
        """o [B, D] -> pred [B, K, F, 2]."""
        return self.proj(o + self.f(o)).view(o.shape[0], self.k, self.t, 2)


class HistoryMLP(nn.Module):
    """A two-layer MLP from the target's own observed history (positions, mask) to K * F * 2 future
    positions, its inputs standardised by the training split's mean and scale (buffers the trainer
    sets, :meth:`standardise`; 0 and 1 until then). Its last layer starts at zero, so
    the model starts where its linear residual does."""

    def __init__(self, steps_in: int, hidden: int, n_modes: int, future_steps: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(steps_in))
        self.register_buffer("scale", torch.ones(steps_in))
        self.net = nn.Sequential(nn.Linear(steps_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, n_modes * future_steps * 2))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    @torch.no_grad()
    def standardise(self, own: torch.Tensor) -> None:
        """Read inputs by the mean and standard deviation (at least 1e-3) of ``own`` [N, 3H]."""
        self.mean.copy_(own.mean(0))
        self.scale.copy_(own.std(0).clamp(min=1e-3))

    def forward(self, own: torch.Tensor) -> torch.Tensor:
        """own [B, 3H] -> [B, K * F * 2]."""
        return self.net((own - self.mean) / self.scale)


class ModeScorer(nn.Module):
    """Logit of each mode from the target's context and that mode's trajectory: one MLP shared by the modes.

    A head on the context alone has to infer each mode from a vector that the linear residual's
    share of the trajectory (a map of the raw history) bypasses; this one reads the mode itself.
    """

    def __init__(self, d: int, future_steps: int):
        super().__init__()
        self.ctx, self.traj = nn.Linear(d, d), nn.Linear(2 * future_steps, d, bias=False)  # one Linear on ctx || traj
        self.out = nn.Sequential(nn.ReLU(), nn.Linear(d, 1))

    def forward(self, ctx: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
        """ctx [B, D], pred [B, K, F, 2] -> logits [B, K]."""
        h = self.ctx(ctx)[:, None] + self.traj(pred.flatten(2).to(ctx.dtype))  # [B, K, D]
        return self.out(h)[..., 0]


class MFTraj(nn.Module):
    """Map-free, behavior-driven trajectory prediction of the target (agent slot 0)."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig()
        self.cfg, ab, d = cfg, cfg.ablation, cfg.node_dim
        self.behavior = None if ab == "A" else BehaviorEncoder(cfg)
        self.position = PositionEncoder(2 if ab == "B" else 4, cfg.d_position)
        layer = MeanGCNLayer if ab == "E" else AdaptiveGCNLayer
        self.interaction = (
            None if ab == "C" else nn.ModuleList(layer(d, cfg.gcn_norm) for _ in range(cfg.gcn_layers))
        )
        self.linformer = (
            None if ab in "CD" else LinformerLayer(d, cfg.n_heads, cfg.lin_k, cfg.max_agents, cfg.d_ff)
        )
        # anchor "dedicated": the decoder and the residual are a K = 1 model's (mode 0), the other
        # modes come from heads created after every other module, so the anchor's network draws the
        # initial weights of a K = 1 model of the same seed
        own = 1 if cfg.anchor == "dedicated" else cfg.n_modes
        self.decoder = ResidualDecoder(d, cfg.gn_groups, own, cfg.future_steps)
        # The paper's residual decoder "comprises a linear residual and projection layer": we read the
        # linear residual as a linear path from the target's observed history (positions, mask) to its
        # future, so the network learns the scene's correction to a kinematic fit, not the fit itself.
        steps_in = 3 * cfg.history_steps
        self.residual = nn.Linear(steps_in, own * cfg.future_steps * 2) if cfg.linear_residual else None
        # history_mlp > 0: the kinematic fit made nonlinear, a small MLP on the same inputs beside the
        # linear residual (not in the paper; off by default). On 3,700 Argoverse 1 training samples the
        # network's context alone did not learn what this MLP learns in a minute (docs/samples.md).
        self.history = (HistoryMLP(steps_in, cfg.history_mlp, own, cfg.future_steps)
                        if cfg.history_mlp else None)
        # the heads on the context, created last and only for K > 1: a K = 1 model draws the same initial
        # weights as before they existed; with a dedicated anchor they draw from a copy of the generator,
        # so the anchor's network also trains on a K = 1 model's random draws (the VRNN's samples)
        with torch.random.fork_rng(devices=[]) if cfg.anchor == "dedicated" else contextlib.nullcontext():
            self._heads(cfg, d, steps_in)

    def _heads(self, cfg: ModelConfig, d: int, steps_in: int) -> None:
        self.score = None
        if cfg.n_modes > 1:
            self.score = (nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, cfg.n_modes))
                          if cfg.score_input == "context" else ModeScorer(d, cfg.future_steps))
        # score_target "mixture": each mode's final point is a Laplace distribution whose scale this
        # head gives (x and y); created after the score head, so no other module's initial weights move
        self.scale = nn.Linear(d, cfg.n_modes * 2) if cfg.n_modes > 1 and cfg.score_target == "mixture" else None
        # anchor "dedicated": modes 1..K-1, a decoder of their own on the context without gradient
        # (and a linear residual of their own), so the winner-takes-all term trains these heads only
        self.modes = self.modes_residual = self.modes_history = None
        if cfg.anchor == "dedicated":
            self.modes = ResidualDecoder(d, cfg.gn_groups, cfg.n_modes - 1, cfg.future_steps)
            if cfg.linear_residual:
                self.modes_residual = nn.Linear(steps_in, (cfg.n_modes - 1) * cfg.future_steps * 2)
            if cfg.history_mlp:
                self.modes_history = HistoryMLP(steps_in, cfg.history_mlp, cfg.n_modes - 1, cfg.future_steps)

    def forward(self, batch: dict, losses: bool = True) -> dict:
        """batch of tensors (``fut`` never read) -> {"pred" [B, K, F, 2], "kl" [], "recon" []}.

        ``losses=False`` (inference in eval mode) leaves out what only the training terms read: the
        same predictions, ``kl`` and ``recon`` zero."""
        if not losses and self.training:
            raise ValueError("model: losses=False is for inference (eval mode): the VRNN samples z in training")
        dev = self.decoder.proj.weight.device
        get = lambda k, dt=torch.float32: torch.as_tensor(batch[k], device=dev).to(dt)
        am = get("agent_mask", torch.bool)  # [B, A]
        m = get("mask", torch.bool) & am[..., None]  # [B, A, H], nothing visible in an absent agent
        b, a, steps = m.shape
        clean = lambda x: torch.where(m[..., None], x, 0.0)  # garbage (even NaN) -> 0
        hist = clean(get("hist"))  # [B, A, H, 2]
        graph = Graph(am)  # the encoders and the GCN run on the present agents only
        mn = graph.nodes(m)  # [N, H]

        # position encoder: disp || rel (relative), or hist (ablation B, absolute)
        x = hist if self.cfg.ablation == "B" else torch.cat([clean(get("disp")), clean(get("rel"))], -1)
        feat = None if self.behavior is None else graph.nodes(clean(get("feat")))
        z, kl, recon = self._encode(graph.nodes(x), feat, mn, losses)  # z^(0) [N, D]

        if self.interaction is not None:
            # p_ij from each agent's last visible position in the target frame (= rel_i - rel_j at t)
            hn = graph.nodes(hist)  # [N, H, 2]
            last = torch.where(mn, torch.arange(steps, device=dev), -1).amax(-1)  # [N], -1 if never seen
            pos = hn.gather(1, last.clamp(min=0)[:, None, None].expand(-1, 1, 2))[:, 0]  # [N, 2], p_ij = pos_i - pos_j
            for layer in self.interaction:
                z = layer(z, pos, graph)
        z = graph.padded(z)  # [B, A, D], zeros in the absent slots (the Linformer masks them)
        ctx = z[:, 0] if self.linformer is None else self.linformer(z, am)  # [B, D]
        if self.residual is not None and steps != self.cfg.history_steps:
            raise WindowMismatch(f"model: built for {self.cfg.history_steps} history steps, the batch has {steps}: "
                                 "its data was preprocessed with other windows (--history-s) than the model's; "
                                 "preprocess it with the options of the model's run")
        own = torch.cat([hist[:, 0].reshape(b, -1), m[:, 0].float()], -1)  # [B, 3H]
        pred = self._decode(self.decoder, self.residual, self.history, ctx, own)  # [B, K, F, 2] (dedicated: [B, 1, F, 2])
        if self.score is None:
            return {"pred": pred, "prob": pred.new_ones(b, 1), "kl": kl, "recon": recon}
        if self.modes is not None:  # the heads read the anchor's context without gradient
            ctx = ctx.detach()
            pred = torch.cat([pred, self._decode(self.modes, self.modes_residual, self.modes_history, ctx, own)], 1)
        # "modes": the head reads the trajectories without gradient, so the score loss ranks the modes
        # and never moves them towards what is easy to rank
        logits = (self.score(ctx) if self.cfg.score_input == "context" else self.score(ctx, pred.detach())).float()
        out = {"pred": pred, "logits": logits, "prob": torch.softmax(logits, -1), "kl": kl, "recon": recon}
        if self.scale is not None:  # [B, K, 2] in metres, at least 1 cm
            # by default from the context without gradient: the likelihood's pull on the scales
            # (1/b - |y - mu|/b^2, in metres) would also reshape the context the decoder reads; on
            # Argoverse 1 either form measured within the seeds' spread (docs/samples.md)
            src = ctx if self.cfg.scale_grad else ctx.detach()
            out["scale"] = F.softplus(self.scale(src).float()).view(b, -1, 2) + MIN_SCALE
        return out

    @staticmethod
    def _decode(decoder: ResidualDecoder, residual: nn.Linear | None, history: HistoryMLP | None,
                ctx: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
        """The decoder's modes from the context, plus the linear residual's and the history MLP's from
        the target's own history."""
        pred = decoder(ctx)  # [B, K, F, 2]
        for path in (residual, history):
            if path is not None:
                pred = pred + path(own).view_as(pred)
        return pred

    def clip_groups(self) -> list[list[nn.Parameter]]:
        """The parameters whose gradient norm is clipped together: all of them, or (anchor "dedicated")
        the anchor's network apart from the heads on its context, so the heads never rescale its steps."""
        if self.modes is None:
            return [list(self.parameters())]
        heads = [p for m in (self.score, self.scale, self.modes, self.modes_residual, self.modes_history) if m is not None
                 for p in m.parameters()]
        ids = {id(p) for p in heads}
        return [[p for p in self.parameters() if id(p) not in ids], heads]

    def _encode(self, x: torch.Tensor, feat: torch.Tensor | None, m: torch.Tensor, losses: bool):
        """Per agent (x [N, H, C], feat [N, H, X] or None, m [N, H]): z^(0) = O_behavior || O_position [N, D],
        and the VRNN's KL and reconstruction averaged over the agents.

        In blocks of ``ENCODER_CHUNK`` agents (the encoders read each agent alone): a batch of 128
        Argoverse samples has ~2,000 agents, whose whole-sequence temporaries (tens of MB each) the
        allocator would map and unmap at every step, the system time of large batches.
        """
        zs, kls, nlls = [], [], []
        for s in range(0, x.shape[0], ENCODER_CHUNK):
            vis = Visible(m[s:s + ENCODER_CHUNK])  # the recurrent encoders run over the visible steps only
            parts = [self.position(x[s:s + ENCODER_CHUNK], vis)]  # [n, Dp]
            if feat is not None:
                ob, kl_n, nll_n = self.behavior(feat[s:s + ENCODER_CHUNK], vis, losses)
                parts.insert(0, ob)  # [n, Db]
                kls.append(kl_n)
                nlls.append(nll_n)
            zs.append(torch.cat(parts, -1))
        z = torch.cat(zs) if zs else x.new_zeros(0, self.cfg.node_dim)
        if not kls:
            return z, x.new_zeros(()), x.new_zeros(())
        return z, torch.cat(kls).mean(), torch.cat(nlls).mean()  # averaged over present agents

    def loss(self, batch: dict, out: dict) -> tuple[torch.Tensor, dict]:
        """Masked smooth-L1 on the future + kl_weight * kl + recon_weight * recon; K > 1: winner takes all.

        K > 1: the regression term reads only the winner, the mode closest to the truth by ``winner``
        (``ade``: the mean L2 error over the observed future steps; ``fde``: the L2 error at the last
        observed one), and ``score_weight`` times the cross-entropy of the score head is added (over
        the samples with at least one observed future step), toward the winner's index
        (``score_target`` ``winner``) or toward softmax(-distance / ``score_temperature``) over the
        modes (``soft``, HiVT's target), the distance being the winner's criterion; or (``mixture``)
        the score term is instead the negative log-likelihood of the true final observed point under
        the K modes as a mixture of Laplace distributions, weights softmax(logits), centres the modes'
        points there without gradient, scales ``out["scale"]`` (:func:`mixture_nll`; QCNet's score
        loss); with ``top_weight`` > 0, that weight times the same smooth-L1 on the most probable mode
        (argmax of the logits); with ``anchor_weight`` > 0, that weight times it on mode 0 of every
        sample (the anchor, trained as K = 1's one mode is). With ``anchor`` ``dedicated`` a sample that
        mode 0 wins adds no winner term (mode 0 is the anchor term's alone), so the K = 1 network's loss
        is the anchor term and the heads' terms reach only the heads.
        """
        pred = out["pred"].float()  # [B, K, F, 2]
        fm = torch.as_tensor(batch["fut_mask"], device=pred.device).bool()  # [B, F]
        fut = torch.where(fm[..., None], torch.as_tensor(batch["fut"], device=pred.device).float(), 0.0)
        b, k, steps, _ = pred.shape
        parts = {}
        if k > 1:
            rows = torch.arange(b, device=pred.device)
            if self.cfg.top_weight > 0:
                # the winner alone trains the mode most often closest; the single-guess metrics score the
                # most probable one, so that mode is also regressed on every sample where it is chosen
                parts["top"] = _masked_smooth_l1(pred[rows, out["logits"].detach().argmax(-1)], fut, fm)
            if self.cfg.anchor_weight > 0:
                # every sample regresses mode 0, as K = 1 regresses its one mode: a central future
                # among the specialised winners, for the score head to pick where it cannot tell them apart
                parts["anchor"] = _masked_smooth_l1(pred[:, 0], fut, fm)
            with torch.no_grad():  # the choice of the winner and the soft target are not differentiated
                dist = mode_distance(pred, fut, fm, self.cfg.winner)  # [B, K]
                best = dist.argmin(-1)  # [B]
                target = best if self.cfg.score_target == "winner" else torch.softmax(
                    -dist / self.cfg.score_temperature, -1)
            seen = fm.any(-1).float()  # samples without an observed future teach no mode
            if self.cfg.score_target == "mixture":
                per = mixture_nll(pred.detach(), out["scale"], out["logits"].float(), fut, fm)
            else:
                per = F.cross_entropy(out["logits"].float(), target, reduction="none")
            parts["score"] = (per * seen).sum() / seen.sum().clamp(min=1)
            pred = pred[rows, best]  # [B, F, 2]
            if self.cfg.anchor == "dedicated":  # a sample mode 0 wins trains no head: the anchor term has it
                fm = fm & (best != 0)[:, None]
        else:
            pred = pred[:, 0]
        traj = _masked_smooth_l1(pred, fut, fm)
        loss = traj + self.cfg.kl_weight * out["kl"] + self.cfg.recon_weight * out["recon"]
        if "score" in parts:
            loss = loss + self.cfg.score_weight * parts["score"]
        if "top" in parts:
            loss = loss + self.cfg.top_weight * parts["top"]
        if "anchor" in parts:
            loss = loss + self.cfg.anchor_weight * parts["anchor"]
        parts = {"traj": traj.detach(), "kl": out["kl"].detach(), "recon": out["recon"].detach(),
                 **{n: v.detach() for n, v in parts.items()}}
        return loss, parts


def _masked_smooth_l1(pred: torch.Tensor, fut: torch.Tensor, fm: torch.Tensor) -> torch.Tensor:
    """pred, fut [B, F, 2], fm bool [B, F] -> smooth-L1 summed over x and y, averaged over the observed steps."""
    err = F.smooth_l1_loss(pred, fut, reduction="none").sum(-1)  # [B, F]
    return (err * fm).sum() / fm.sum().clamp(min=1)


def _last_observed(fm: torch.Tensor) -> torch.Tensor:
    """fm bool [B, F] -> the index of each sample's last observed future step [B] (0 where none is)."""
    return torch.where(fm, torch.arange(fm.shape[1], device=fm.device), 0).amax(-1)


def mixture_nll(pred: torch.Tensor, scale: torch.Tensor, logits: torch.Tensor, fut: torch.Tensor,
                fm: torch.Tensor) -> torch.Tensor:
    """-log sum_k p_k prod_c Laplace(y_c; mu_kc, b_kc) per sample [B], at the last observed future step.

    pred [B, K, F, 2] (mu: each mode's point at that step), scale [B, K, 2] (b), logits [B, K]
    (p = softmax), fut [B, F, 2] (y), fm bool [B, F]. The final point is what minFDE and
    brier-minFDE score; a sample with no observed step gets a value that the caller masks out.
    """
    b, k = logits.shape
    last = _last_observed(fm)
    mu = pred.gather(2, last[:, None, None, None].expand(b, k, 1, 2))[:, :, 0]  # [B, K, 2]
    y = fut.gather(1, last[:, None, None].expand(b, 1, 2))  # [B, 1, 2]
    log_lap = (-torch.log(2 * scale) - (y - mu).abs() / scale).sum(-1)  # [B, K]
    return -torch.logsumexp(torch.log_softmax(logits, -1) + log_lap, -1)


def mode_distance(pred: torch.Tensor, fut: torch.Tensor, fm: torch.Tensor, criterion: str) -> torch.Tensor:
    """pred [B, K, F, 2], fut [B, F, 2], fm bool [B, F] -> each mode's distance to the truth [B, K].

    ``ade``: the mean L2 error over the observed future steps; ``fde``: the L2 error at the last
    observed step (the final one where the future is whole, as the metrics score it). A sample with
    no observed step gets 0 for every mode.
    """
    l2 = (pred - fut[:, None]).norm(dim=-1) * fm[:, None]  # [B, K, F]
    if criterion == "ade":
        return l2.sum(-1) / fm.sum(-1, keepdim=True).clamp(min=1)
    last = _last_observed(fm)  # [B]
    return l2.gather(2, last[:, None, None].expand(-1, l2.shape[1], 1))[..., 0]


def param_counts(model: MFTraj) -> dict[str, int]:
    """Trainable parameters per top-level module (0 where ablated) and ``"total"``."""
    names = ("behavior", "position", "interaction", "linformer", "decoder", "residual", "history", "score", "scale",
             "modes", "modes_residual", "modes_history")
    counts = {
        n: sum(p.numel() for p in getattr(model, n).parameters()) if getattr(model, n) is not None else 0
        for n in names
    }
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts
