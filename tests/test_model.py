"""The MFTraj network: shapes, masks, ablations, one optimiser step, save/load, no access to the future,
K = 1 unchanged by the multimodal head, the winner-takes-all loss of K > 1."""

import dataclasses
import io

import pytest
import torch
import torch.nn.functional as F
from mftraj.model.model import (
    ABLATIONS,
    AdaptiveGCNLayer,
    BehaviorEncoder,
    Graph,
    MeanGCNLayer,
    LinformerLayer,
    MFTraj,
    ModelConfig,
    PositionEncoder,
    ResidualDecoder,
    Visible,
    MIN_SCALE,
    WindowMismatch,
    param_counts,
)
from mftraj.pipeline.schema import InputError

H, FUT, X = 20, 30, 18


def make_batch(b: int = 3, a: int = 4, seed: int = 0, drop: float = 0.2) -> dict:
    """A seeded batch in the reader's layout, hidden steps and absent agents zeroed as the reader does."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(b, a, H, generator=g) > drop
    mask[:, 0, -1] = True  # the target is seen at t
    agent_mask = torch.ones(b, a, dtype=torch.bool)
    if a > 2:
        agent_mask[0, -1] = False
    mask &= agent_mask[..., None]
    hist = torch.cumsum(torch.randn(b, a, H, 2, generator=g), 2) * mask[..., None]
    disp = torch.zeros_like(hist)
    both = mask[:, :, 1:] & mask[:, :, :-1]
    disp[:, :, 1:] = (hist[:, :, 1:] - hist[:, :, :-1]) * both[..., None]
    rel = (hist - hist[:, :1]) * (mask & mask[:, :1])[..., None]
    feat = torch.randn(b, a, H, X, generator=g) * mask[..., None]
    fut = torch.cumsum(torch.randn(b, FUT, 2, generator=g), 1)
    fut_mask = torch.ones(b, FUT, dtype=torch.bool)
    fut_mask[0, 20:] = False
    return {
        "hist": hist,
        "disp": disp,
        "rel": rel,
        "feat": feat,
        "mask": mask,
        "agent_mask": agent_mask,
        "fut": fut,
        "fut_mask": fut_mask,
    }


def build(seed: int = 0, **kw) -> MFTraj:
    torch.manual_seed(seed)
    return MFTraj(ModelConfig(**kw))


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny tensors: intra-op threads only spin, and badly so on a loaded machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def models(one_thread) -> dict:
    return {ab: build(ablation=ab).eval() for ab in ABLATIONS}


@pytest.mark.parametrize("a", [1, 3, 17])
@pytest.mark.parametrize("k", [1, 3])
def test_shapes(a, k):
    model = build(n_modes=k)
    batch = make_batch(b=2, a=a)
    out = model(batch)
    assert out["pred"].shape == (2, k, FUT, 2)
    assert out["kl"].shape == () and out["kl"] > 0
    assert out["prob"].shape == (2, k)
    torch.testing.assert_close(out["prob"].sum(-1), torch.ones(2))
    loss, parts = model.loss(batch, out)
    assert loss.shape == () and torch.isfinite(loss)
    assert set(parts) == ({"traj", "kl", "recon"} | ({"score", "anchor"} if k > 1 else set()))


def test_future_never_read(models):
    batch = make_batch()
    no_fut = {k: v for k, v in batch.items() if not k.startswith("fut")}
    for model in models.values():
        with torch.no_grad():
            torch.testing.assert_close(model(no_fut)["pred"], model(batch)["pred"], rtol=0, atol=0)


@pytest.mark.parametrize("k", [1, 6])
def test_inference_without_losses_gives_the_same_predictions(models, k):
    """``losses=False`` skips the VRNN's prior and decoder: bit for bit the same outputs in eval mode."""
    batch = make_batch(b=4, a=5)
    for model in [*models.values(), build(n_modes=k).eval()]:
        with torch.no_grad():
            full, lean = model(batch), model(batch, losses=False)
        for key in ("pred", "prob"):
            torch.testing.assert_close(lean[key], full[key], rtol=0, atol=0)
        assert float(lean["kl"]) == float(lean["recon"]) == 0.0
    with pytest.raises(ValueError, match="inference"):
        build().train()(batch, losses=False)


@pytest.mark.parametrize("ab", ABLATIONS)
def test_absent_agents_change_nothing(models, ab):
    model, batch = models[ab], make_batch(b=3, a=3)
    g = torch.Generator().manual_seed(1)
    extra, padded = 5, {}
    for k, v in batch.items():
        if k in ("fut", "fut_mask"):
            padded[k] = v
        elif v.dtype == torch.bool:  # garbage masks too: agent_mask alone must rule them out
            junk = torch.rand(v.shape[0], extra, *v.shape[2:], generator=g) > 0.5
            padded[k] = torch.cat([v, junk if k != "agent_mask" else torch.zeros_like(junk)], 1)
        else:
            junk = torch.randn(v.shape[0], extra, *v.shape[2:], generator=g) * 1e3
            junk[0, 0] = float("nan")
            padded[k] = torch.cat([v, junk], 1)
    with torch.no_grad():
        torch.testing.assert_close(model(padded)["pred"], model(batch)["pred"], rtol=0, atol=1e-6)
        torch.testing.assert_close(model(padded)["kl"], model(batch)["kl"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("ab", ABLATIONS)
def test_hidden_steps_change_nothing(models, ab):
    model, batch = models[ab], make_batch(b=3, a=5, drop=0.4)
    g = torch.Generator().manual_seed(2)
    dirty = dict(batch)
    hidden = ~batch["mask"]
    for k in ("hist", "disp", "rel", "feat"):
        junk = torch.randn(batch[k].shape, generator=g) * 1e3
        junk[hidden & (torch.rand(hidden.shape, generator=g) < 0.1)] = float("nan")
        dirty[k] = torch.where(hidden[..., None], junk, batch[k])
    with torch.no_grad():
        torch.testing.assert_close(model(dirty)["pred"], model(batch)["pred"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("ab", ABLATIONS)
def test_padding_never_updates_the_state(models, ab):
    """Five hidden leading steps give what the last fifteen steps alone give (encoders and GCN;
    the linear residual reads a fixed number of steps, so it is off here and tested below)."""
    model = build(ablation=ab, linear_residual=False).eval()
    batch = make_batch(b=3, a=4)
    batch["mask"][:, :, :5] = False
    for k in ("hist", "disp", "rel", "feat"):
        batch[k][:, :, :5] = 0.0
    batch["disp"][:, :, 5] = 0.0  # its previous step is now hidden
    short = {k: v[:, :, 5:] if k in ("hist", "disp", "rel", "feat", "mask") else v for k, v in batch.items()}
    with torch.no_grad():
        torch.testing.assert_close(model(batch)["pred"], model(short)["pred"], rtol=0, atol=1e-6)
        torch.testing.assert_close(model(batch)["kl"], model(short)["kl"], rtol=0, atol=1e-6)


def test_vrnn_kl_is_gaussian_kl_over_visible_steps(models):
    vrnn = models["F"].behavior.vrnn
    x = torch.randn(3, 6, X)
    m = torch.zeros(3, 6, dtype=torch.bool)
    m[1, 0] = True
    with torch.no_grad():
        vis = Visible(m)
        _, kl, nll = vrnn(vis.left(x), vis)
        h = torch.zeros(3, vrnn.h_dim)  # the state before step 0
        pr, en = vrnn.prior(h), vrnn.enc(torch.cat([vrnn.phi_x(x[:, 0]), h], -1))
        p = torch.distributions.Normal(
            vrnn.prior_mean(pr), torch.nn.functional.softplus(vrnn.prior_std(pr)) + 1e-4
        )
        q = torch.distributions.Normal(
            vrnn.enc_mean(en), torch.nn.functional.softplus(vrnn.enc_std(en)) + 1e-4
        )
        ref = torch.distributions.kl_divergence(q, p).sum(-1)
    torch.testing.assert_close(kl, torch.stack([kl.new_zeros(()), ref[1], kl.new_zeros(())]))
    assert nll[0] == 0 and nll[2] == 0 and nll[1] > 0


def _stepwise_behavior(enc: BehaviorEncoder, x: torch.Tensor, m: torch.Tensor):
    """The behavior encoder as a loop over every step, each state update masked (the code before Visible)."""
    v = enc.vrnn
    h, kl, nll, outs = x.new_zeros(len(x), v.h_dim), x.new_zeros(len(x)), x.new_zeros(len(x)), []
    for t in range(x.shape[1]):
        mt = m[:, t]
        px = v.phi_x(x[:, t])
        en = v.enc(torch.cat([px, h], -1))
        q_mu, q_sd = v.enc_mean(en), F.softplus(v.enc_std(en)) + 1e-4
        z = q_mu + q_sd * torch.randn_like(q_sd) if v.training else q_mu
        pz, pr = v.phi_z(z), v.prior(h)
        p_mu, p_sd = v.prior_mean(pr), F.softplus(v.prior_std(pr)) + 1e-4
        x_hat = v.dec(torch.cat([pz, h], -1))
        kl = kl + torch.where(mt, (torch.log(p_sd / q_sd) + (q_sd**2 + (q_mu - p_mu) ** 2) / (2 * p_sd**2) - 0.5).sum(-1), 0.0)
        nll = nll + torch.where(mt, 0.5 * ((x_hat - x[:, t]) ** 2).sum(-1), 0.0)
        h = torch.where(mt[:, None], v.rnn(torch.cat([px, pz], -1), h), h)
        outs.append(torch.cat([pz, h], -1))
    g = x.new_zeros(len(x), enc.d)
    for t in range(x.shape[1]):
        g = torch.where(m[:, t, None], enc.gru(outs[t], g), g)
    return g, kl, nll


def _stepwise_position(enc: PositionEncoder, x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    h = c = x.new_zeros(2, len(x), enc.d)
    for t in range(x.shape[1]):
        _, (h1, c1) = enc.lstm(x[None, :, t], (h, c))
        mt = m[None, :, t, None]
        h, c = torch.where(mt, h1, h), torch.where(mt, c1, c)
    return h[-1]


@pytest.mark.parametrize("train", [False, True])
def test_encoders_over_visible_steps_equal_the_masked_stepwise_loops(train, monkeypatch):
    """Visible: the encoders run over each agent's visible steps (whole-sequence GRU and LSTM calls,
    the VRNN dropping an agent after its last one) and give the outputs, KL, NLL and gradients of
    the loops that mask every agent's update at every step; masks with gaps, leading and trailing
    hidden steps, agents never visible. In training the VRNN's noise is set to 0 on both sides, as
    its draws are laid out differently."""
    monkeypatch.setattr(torch, "randn_like", torch.zeros_like)
    cfg = ModelConfig()
    torch.manual_seed(3)
    beh, pos = BehaviorEncoder(cfg).train(train), PositionEncoder(4, cfg.d_position).train(train)
    g = torch.Generator().manual_seed(4)
    m = torch.rand(40, H, generator=g) > 0.4
    m[:5] = False  # never visible
    m[5:10] = True  # always
    m[10:15, :12] = False  # appear late, stay
    m[15:20, 8:] = False  # leave early
    feat = torch.randn(40, H, X, generator=g) * m[..., None]
    xpos = torch.randn(40, H, 4, generator=g) * m[..., None]
    vis = Visible(m)
    got = (*beh(feat, vis), pos(xpos, vis))
    ref = (*_stepwise_behavior(beh, feat, m), _stepwise_position(pos, xpos, m))
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert got[0][:5].abs().max() == 0 and got[3][:5].abs().max() == 0 and got[1][:5].abs().max() == 0
    params = [*beh.parameters(), *pos.parameters()]
    w = torch.randn(got[0].shape, generator=g), torch.randn(got[3].shape, generator=g)
    grads = [torch.autograd.grad((o[0] * w[0]).sum() + o[1].sum() + o[2].sum() + (o[3] * w[1]).sum(), params)
             for o in (got, ref)]
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_behavior_encoder_cost_follows_the_visible_steps():
    """The VRNN and the behavior GRU run over the visible (agent, step) rows only: hiding half the
    agents' steps but one cuts the behavior encoder's matmul FLOPs in the proportion of the visible
    rows (the GRU once ran over every agent's padded steps, whatever was hidden)."""
    from torch.utils.flop_counter import FlopCounterMode

    beh = BehaviorEncoder(ModelConfig()).eval()
    feat = torch.randn(10, H, X)

    def flops(m):
        fc = FlopCounterMode(display=False)
        with fc, torch.no_grad():
            beh(feat * m[..., None], Visible(m), losses=False)
        return fc.get_total_flops()

    full = torch.ones(10, H, dtype=torch.bool)
    short = full.clone()
    short[5:, :-1] = False  # five agents seen at t only
    assert flops(short) / flops(full) == pytest.approx(short.sum().item() / full.sum().item(), rel=1e-3)


@pytest.mark.parametrize("ab", ["F", "A"])
def test_encoders_in_blocks_of_agents_change_nothing(models, ab, monkeypatch):
    """ENCODER_CHUNK: the encoders in blocks of 3 agents give the predictions, KL and reconstruction of one block."""
    import mftraj.model.model as mm

    model, batch = models[ab], make_batch(b=4, a=5, drop=0.3)
    with torch.no_grad():
        whole = model(batch)
        monkeypatch.setattr(mm, "ENCODER_CHUNK", 3)
        blocks = model(batch)
    for key in ("pred", "kl", "recon"):
        torch.testing.assert_close(blocks[key], whole[key], rtol=0, atol=1e-6)


def test_default_param_count():
    counts = param_counts(build())
    assert abs(counts["total"] - 1_961_000) <= 0.05 * 1_961_000, counts
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")


def test_ablations_change_the_network(models):
    c = {ab: param_counts(m) for ab, m in models.items()}
    assert c["A"]["behavior"] == 0 and all(c[ab]["behavior"] > 0 for ab in "BCDEF")
    assert c["C"]["interaction"] == 0 and c["C"]["linformer"] == 0
    assert c["D"]["linformer"] == 0 and c["D"]["interaction"] == c["F"]["interaction"]
    assert 0 < c["E"]["interaction"] != c["F"]["interaction"]
    assert models["A"](make_batch())["kl"] == 0
    batch = make_batch()
    with torch.no_grad():
        preds = {ab: m(batch)["pred"] for ab, m in models.items()}
    for ab in "ABCDE":  # same seed, same batch: every ablation is a different function
        assert not torch.allclose(preds[ab], preds["F"]), ab


def test_b_reads_absolute_positions(models):
    """B reads hist and ignores disp/rel; F the other way round."""
    batch = make_batch()
    moved = dict(batch, disp=batch["disp"] * 2, rel=batch["rel"] * 2)
    with torch.no_grad():
        torch.testing.assert_close(models["B"](moved)["pred"], models["B"](batch)["pred"], rtol=0, atol=0)
        assert not torch.allclose(models["F"](moved)["pred"], models["F"](batch)["pred"])


def test_adam_step_lowers_loss():
    model, batch = build().train(), make_batch(b=4, a=5)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(2):
        torch.manual_seed(3)  # the same VRNN samples in both passes
        loss, _ = model.loss(batch, model(batch))
        losses.append(loss.item())
        opt.zero_grad()
        loss.backward()
        assert all(p.grad is not None for p in model.parameters())  # no dead module
        opt.step()
    assert losses[1] < losses[0]


def test_deterministic_on_cpu():
    batch = make_batch()
    outs = []
    for _ in range(2):
        model = build(seed=5).train()
        torch.manual_seed(6)
        outs.append(model(batch))
    torch.testing.assert_close(outs[0]["pred"], outs[1]["pred"], rtol=0, atol=0)
    torch.testing.assert_close(outs[0]["kl"], outs[1]["kl"], rtol=0, atol=0)


def test_state_dict_round_trip(models):
    buf = io.BytesIO()
    torch.save(models["F"].state_dict(), buf)
    other = build(seed=9).eval()
    other.load_state_dict(torch.load(io.BytesIO(buf.getvalue())))
    batch = make_batch()
    with torch.no_grad():
        torch.testing.assert_close(other(batch)["pred"], models["F"](batch)["pred"], rtol=0, atol=0)


def test_best_of_k_loss():
    model, batch = build(n_modes=3, score_target="winner", anchor_weight=0.0), make_batch(b=2, a=2)
    fut = batch["fut"]
    pred = torch.stack([fut + 5, fut, fut - 5], 1)  # mode 1 is exact
    zero = torch.zeros(())
    sure = torch.tensor([[-1e4, 1e4, -1e4]] * 2)  # the score head certain of mode 1: cross-entropy 0
    loss, parts = model.loss(batch, {"pred": pred, "logits": sure, "kl": zero, "recon": zero})
    assert loss.item() == 0.0 and parts["traj"].item() == 0.0 and parts["score"].item() == 0.0
    # masked future steps never count
    far = pred.clone()
    far[0, :, 20:] = 1e6
    assert model.loss(batch, {"pred": far, "logits": sure, "kl": zero, "recon": zero})[0].item() == 0.0


def test_winner_is_the_mode_with_the_lowest_mean_error_over_observed_steps():
    """Mode 0 is exact but for one step 3 m off (mean error 3/F); mode 1 is 0.5 m off everywhere
    (lower final error): mode 0 wins. In sample 0 the steps after 20 are unobserved, and mode 2 is
    exact on the observed ones only; it wins there. By hand: smooth-L1 of the winner over the observed
    steps, plus the cross-entropy of the given logits on the winner's index."""
    model, batch = build(n_modes=3, score_weight=0.5, kl_weight=0.0, recon_weight=0.0, anchor_weight=0.0, winner="ade",
                         score_target="winner"), make_batch(b=2, a=2)
    fut, fm = batch["fut"], batch["fut_mask"]  # fm[0, 20:] is False
    m0 = fut.clone()
    m0[:, 19, 0] += 3.0  # the last observed step of sample 0, a middle step of sample 1
    m1 = fut + torch.tensor([0.5, 0.0])
    m2 = fut + 10.0
    m2[0, :20] = fut[0, :20]
    pred = torch.stack([m0, m1, m2], 1)
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, -1.0]])
    zero = torch.zeros(())
    loss, parts = model.loss(batch, {"pred": pred, "logits": logits, "kl": zero, "recon": zero})
    # winners: sample 0 mode 2 (error 0), sample 1 mode 0 (one step of smooth-L1 3 - 0.5 = 2.5)
    traj = 2.5 / (20 + 30)
    ce = (-torch.log_softmax(logits[0], 0)[2] - torch.log_softmax(logits[1], 0)[0]) / 2
    torch.testing.assert_close(parts["traj"], torch.tensor(traj))
    torch.testing.assert_close(parts["score"], ce)
    torch.testing.assert_close(loss, traj + 0.5 * ce)
    # a sample with no observed future step teaches no mode
    none = dict(batch, fut_mask=fm.clone())
    none["fut_mask"][0] = False
    _, p2 = model.loss(none, {"pred": pred, "logits": logits, "kl": zero, "recon": zero})
    torch.testing.assert_close(p2["score"], -torch.log_softmax(logits[1], 0)[0])


def _final_step_off_modes(batch: dict) -> torch.Tensor:
    """Three modes: 0 exact but 3 m off in x at each sample's last observed step (step 19 of sample 0,
    whose steps from 20 are unobserved; step 29 of sample 1), 1 0.5 m off in x everywhere, 2 10 m off
    in x and y but exact on sample 0's observed steps."""
    fut = batch["fut"]
    m0 = fut.clone()
    m0[0, 19, 0] += 3.0
    m0[1, 29, 0] += 3.0
    m1 = fut + torch.tensor([0.5, 0.0])
    m2 = fut + 10.0
    m2[0, :20] = fut[0, :20]
    return torch.stack([m0, m1, m2], 1)


@pytest.mark.parametrize("winner", ["ade", "fde"])
def test_winner_criterion(winner):
    """Sample 1: by mean error mode 0 wins (3 m at one step of 30: 0.1 m, against 0.5 m), by the final
    error mode 1 (0.5 m against 3 m). Sample 0: mode 2 is exact on every observed step, it wins by
    both. By hand: smooth-L1 of the winner over the 50 observed steps; the winner's cross-entropy."""
    model = build(n_modes=3, kl_weight=0.0, recon_weight=0.0, anchor_weight=0.0, winner=winner,
                  score_target="winner")
    batch = make_batch(b=2, a=2)
    pred, zero = _final_step_off_modes(batch), torch.zeros(())
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, -1.0]])
    loss, parts = model.loss(batch, {"pred": pred, "logits": logits, "kl": zero, "recon": zero})
    w1 = 0 if winner == "ade" else 1
    traj = 2.5 / 50 if winner == "ade" else 30 * 0.5 * 0.5**2 / 50  # smooth-L1: |e| - 0.5, or 0.5 e^2 below 1
    ce = (-torch.log_softmax(logits[0], 0)[2] - torch.log_softmax(logits[1], 0)[w1]) / 2
    torch.testing.assert_close(parts["traj"], torch.tensor(traj))
    torch.testing.assert_close(loss, traj + ce)


def test_soft_score_target_is_softmax_of_minus_the_distance():
    """score_target soft: cross-entropy toward softmax(-FDE / T), the FDEs written out by hand
    (sample 0's at its last observed step, 19)."""
    model = build(n_modes=3, kl_weight=0.0, recon_weight=0.0, anchor_weight=0.0, winner="fde", score_target="soft",
                  score_temperature=2.0)
    batch = make_batch(b=2, a=2)
    pred, zero = _final_step_off_modes(batch), torch.zeros(())
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, -1.0]])
    fde = torch.tensor([[3.0, 0.5, 0.0], [3.0, 0.5, 200**0.5]])
    target = torch.softmax(-fde / 2.0, -1)
    ce = -(target * torch.log_softmax(logits, -1)).sum(-1).mean()
    loss, parts = model.loss(batch, {"pred": pred, "logits": logits, "kl": zero, "recon": zero})
    torch.testing.assert_close(parts["score"], ce)
    torch.testing.assert_close(loss, 30 * 0.5 * 0.5**2 / 50 + ce)


def test_mixture_score_target_is_the_laplace_mixture_likelihood_of_the_final_point():
    """score_target mixture: the score term is -log sum_k p_k Lap(y; mu_k, b_k) at each sample's last
    observed step, written out by hand here (sample 0's step 19: modes 3, 0.5 and 0 m off in x and
    0 in y; sample 1's step 29: 3 and 0.5 m off in x, 10 m in x and y), p = softmax(logits)."""
    model = build(n_modes=3, kl_weight=0.0, recon_weight=0.0, anchor_weight=0.0, score_target="mixture")
    batch = make_batch(b=2, a=2)
    pred, zero = _final_step_off_modes(batch), torch.zeros(())
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, -1.0]])
    scale = torch.tensor([[[1.0, 2.0], [0.5, 0.5], [4.0, 1.0]], [[1.0, 1.0], [2.0, 3.0], [0.5, 8.0]]])
    off = torch.tensor([[[3.0, 0.0], [0.5, 0.0], [0.0, 0.0]], [[3.0, 0.0], [0.5, 0.0], [10.0, 10.0]]])
    lik = (torch.exp(-off / scale) / (2 * scale)).prod(-1)  # [B, K]
    nll = -torch.log((torch.softmax(logits, -1) * lik).sum(-1))
    loss, parts = model.loss(batch, {"pred": pred, "logits": logits, "scale": scale, "kl": zero, "recon": zero})
    torch.testing.assert_close(parts["score"], nll.mean())
    torch.testing.assert_close(loss, 2.5 / 50 + nll.mean())  # the ade winner's smooth-L1, as for the other targets
    none = dict(batch, fut_mask=batch["fut_mask"].clone())  # no observed step: the sample teaches no score
    none["fut_mask"][0] = False
    _, p2 = model.loss(none, {"pred": pred, "logits": logits, "scale": scale, "kl": zero, "recon": zero})
    torch.testing.assert_close(p2["score"], nll[1])


def test_mixture_score_loss_ranks_the_modes_and_never_moves_them():
    """The mixture term raises the logit of the mode nearest the truth and lowers the far one's, and
    leaves the trajectories' gradient as it is without it (their centres are detached); its scales
    shrink toward the error of a near mode."""
    batch = make_batch(b=2, a=2)
    fut, zero = batch["fut"], torch.zeros(())
    grads = []
    for w in (0.0, 1.0):
        model = build(n_modes=2, kl_weight=0.0, recon_weight=0.0, anchor_weight=0.0, score_target="mixture",
                      score_weight=w)
        pred = torch.stack([fut + 0.1, fut + 5.0], 1).requires_grad_()
        logits = torch.zeros(2, 2, requires_grad=True)
        scale = torch.full((2, 2, 2), 2.0, requires_grad=True)
        loss, _ = model.loss(batch, {"pred": pred, "logits": logits, "scale": scale, "kl": zero, "recon": zero})
        loss.backward()
        grads.append(pred.grad)
    assert (logits.grad[:, 0] < 0).all() and (logits.grad[:, 1] > 0).all()  # descent raises mode 0
    assert (scale.grad[:, 0] > 0).all()  # the near mode's 2 m scale is too wide for a 0.1 m error
    torch.testing.assert_close(grads[0], grads[1])


def test_mixture_score_target_builds_a_scale_head_and_round_trips():
    """Only score_target mixture (K > 1) builds the scale head, created last: a default K = 6 model
    draws the same weights as before it existed. Its scales are at least MIN_SCALE, its gradient
    reaches no other module unless scale_grad, and a checkpoint rebuilds the same outputs."""
    assert build(n_modes=6).scale is None and build().scale is None
    with pytest.raises(ValueError, match="scale-grad"):
        ModelConfig(n_modes=6, scale_grad=True)  # a switch of the mixture target only, never silently ignored
    plain, mixed = build(n_modes=6), build(n_modes=6, score_target="mixture")
    for (n, p), (n2, p2) in zip(plain.named_parameters(), mixed.named_parameters()):
        assert n == n2 and torch.equal(p, p2)
    assert param_counts(mixed)["scale"] == (mixed.cfg.node_dim + 1) * 12 and param_counts(plain)["scale"] == 0
    batch = make_batch(b=3, a=4)
    mixed.eval()
    with torch.no_grad():
        out = mixed(batch, losses=False)
    assert out["scale"].shape == (3, 6, 2) and (out["scale"] >= MIN_SCALE).all()
    mixed.train()
    mixed(batch)["scale"].sum().backward()  # the scale head reads the context without gradient
    assert all((p.grad is None) != n.startswith("scale.") for n, p in mixed.named_parameters())
    mixed.zero_grad(set_to_none=True)
    mixed.eval()
    through = build(n_modes=6, score_target="mixture", scale_grad=True).train()
    through(batch)["scale"].sum().backward()  # scale_grad: it reaches the encoder, never the decoder
    grads = {n: p.grad for n, p in through.named_parameters()}
    assert grads["linformer.q.weight"].abs().sum() > 0 and grads["decoder.proj.weight"] is None
    back = build(seed=5, **dataclasses.asdict(mixed.cfg)).eval()
    back.load_state_dict(mixed.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(back(batch, losses=False)["scale"], out["scale"], rtol=0, atol=0)


def test_top_weight_regresses_the_most_probable_mode():
    """top_weight w: w times the smooth-L1 of the argmax-logit mode is added. Logits pick mode 0 in
    sample 0 (3 m off at its last observed step: 2.5) and mode 1 in sample 1 (0.5 m off at 30 steps:
    30 * 0.125); the ade winners are modes 2 and 0 as before. The choice is not differentiated: the
    logits get the same gradient with and without the term."""
    batch = make_batch(b=2, a=2)
    pred, zero = _final_step_off_modes(batch), torch.zeros(())
    logits = torch.tensor([[2.0, 1.0, 0.0], [0.0, 1.0, -1.0]])
    grads = []
    for w in (0.0, 0.5):
        model = build(n_modes=3, kl_weight=0.0, recon_weight=0.0, anchor_weight=0.0, winner="ade",
                      score_target="winner", top_weight=w)
        lg = logits.clone().requires_grad_()
        loss, parts = model.loss(batch, {"pred": pred, "logits": lg, "kl": zero, "recon": zero})
        loss.backward()
        grads.append(lg.grad)
        ce = (-torch.log_softmax(logits[0], 0)[2] - torch.log_softmax(logits[1], 0)[0]) / 2
        top = (2.5 + 30 * 0.5 * 0.5**2) / 50
        torch.testing.assert_close(loss.detach(), torch.tensor(2.5 / 50) + ce + w * top)
        assert ("top" in parts) == (w > 0)
    torch.testing.assert_close(parts["top"], torch.tensor(top))
    torch.testing.assert_close(grads[0], grads[1])


def test_anchor_weight_regresses_mode_0_on_every_sample():
    """anchor_weight w: w times the smooth-L1 of mode 0 on every sample is added, winner or not. Mode 0
    is 3 m off at one observed step of each sample (2.5 each, over 20 + 30 observed steps); the ade
    winners stay modes 2 and 0. So mode 0 of sample 0, no winner there, is trained only by the anchor.
    At K = 1, whose one mode is the anchor already, the weight is recorded as 0 (a K = 1 record never
    depends on it)."""
    batch = make_batch(b=2, a=2)
    base, zero = _final_step_off_modes(batch), torch.zeros(())
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, -1.0]])
    ce = (-torch.log_softmax(logits[0], 0)[2] - torch.log_softmax(logits[1], 0)[0]) / 2
    for w in (0.0, 2.0):
        model = build(n_modes=3, kl_weight=0.0, recon_weight=0.0, winner="ade", score_target="winner",
                      anchor_weight=w)
        pred = base.clone().requires_grad_()
        loss, parts = model.loss(batch, {"pred": pred, "logits": logits, "kl": zero, "recon": zero})
        torch.testing.assert_close(loss.detach(), torch.tensor(2.5 / 50) + ce + w * 0.1)
        assert ("anchor" in parts) == (w > 0)
        loss.backward()
        assert (pred.grad[0, 0].abs().sum() > 0) == (w > 0)
        assert pred.grad[0, 1].abs().sum() == 0  # never a winner, never the anchor
    torch.testing.assert_close(parts["anchor"], torch.tensor(0.1))
    assert ModelConfig(anchor_weight=2.0).anchor_weight == ModelConfig().anchor_weight == 0.0
    assert (ModelConfig(n_modes=6).anchor_weight, ModelConfig(n_modes=6, anchor_weight=2.0).anchor_weight) == (1.0, 2.0)


def test_mode_score_head_reads_detached_trajectories():
    """score_input modes: the score loss moves the head and the encoder, never the trajectories (the
    decoder and the linear residual get no gradient from it); the head is one MLP per mode, so
    swapping two modes' trajectories swaps their logits."""
    model, batch = build(n_modes=4, score_input="modes").train(), make_batch(b=3, a=4)
    out = model(batch)
    _, parts = model.loss(batch, out)
    out["logits"].sum().backward()  # the score term alone (parts are detached)
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(grads[n] is None for n in grads if n.startswith(("decoder.", "residual.")))
    assert all(grads[n] is not None and grads[n].abs().sum() > 0 for n in grads if n.startswith("score."))
    assert grads["linformer.q.weight"].abs().sum() > 0
    assert parts["score"] > 0
    ctx, pred = torch.randn(2, model.cfg.node_dim), torch.randn(2, 4, FUT, 2)
    with torch.no_grad():
        a, b = model.score(ctx, pred), model.score(ctx, pred[:, [1, 0, 2, 3]])
    torch.testing.assert_close(b, a[:, [1, 0, 2, 3]])
    assert not torch.allclose(a[:, 0], a[:, 1])


def test_mode_score_head_round_trips_a_checkpoint():
    """A model with the per-mode head rebuilds from its config and state dict to the same outputs."""
    cfg = ModelConfig(n_modes=3, score_input="modes", winner="fde", score_target="soft")
    model, batch = build(**dataclasses.asdict(cfg)).eval(), make_batch(b=2, a=3)
    buf = io.BytesIO()
    torch.save({"cfg": dataclasses.asdict(cfg), "model": model.state_dict()}, buf)
    ck = torch.load(io.BytesIO(buf.getvalue()), weights_only=False)
    back = MFTraj(ModelConfig(**ck["cfg"])).eval()
    back.load_state_dict(ck["model"])
    with torch.no_grad():
        a, b = model(batch), back(batch)
    torch.testing.assert_close(a["logits"], b["logits"], rtol=0, atol=0)
    assert any(k.startswith("score.traj") for k in ck["model"])


def test_multimodal_step_trains_every_module():
    model, batch = build(n_modes=6).train(), make_batch(b=4, a=5)
    assert param_counts(model)["score"] > 0
    loss, parts = model.loss(batch, model(batch))
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    assert parts["score"] > 0


def _old_construction(cfg: ModelConfig) -> torch.nn.ModuleDict:
    """MFTraj's modules as the single-trajectory network created them, in its order (ablation F)."""
    d = cfg.node_dim
    return torch.nn.ModuleDict({
        "behavior": BehaviorEncoder(cfg),
        "position": PositionEncoder(4, cfg.d_position),
        "interaction": torch.nn.ModuleList(AdaptiveGCNLayer(d, cfg.gcn_norm) for _ in range(cfg.gcn_layers)),
        "linformer": LinformerLayer(d, cfg.n_heads, cfg.lin_k, cfg.max_agents, cfg.d_ff),
        "decoder": ResidualDecoder(d, cfg.gn_groups, cfg.n_modes, cfg.future_steps),
        "residual": torch.nn.Linear(3 * cfg.history_steps, cfg.n_modes * cfg.future_steps * 2),
    })


def _old_loss(model: MFTraj, batch: dict, out: dict) -> torch.Tensor:
    """The single-trajectory loss, written out: masked smooth-L1 of mode 0 plus the VRNN terms."""
    fm = batch["fut_mask"]
    fut = torch.where(fm[..., None], batch["fut"], 0.0)
    err = F.smooth_l1_loss(out["pred"][:, 0].float(), fut, reduction="none").sum(-1)
    traj = (err * fm).sum() / fm.sum().clamp(min=1)
    return traj + model.cfg.kl_weight * out["kl"] + model.cfg.recon_weight * out["recon"]


def test_one_mode_is_the_single_trajectory_network_bit_for_bit():
    """K = 1: no score head, the same parameters drawn in the same order from the same seed (the RNG
    ends in the same state), the same loss, and one Adam step gives the same weights as a step on
    the written-out old loss."""
    cfg = ModelConfig(n_modes=1)
    torch.manual_seed(11)
    new = MFTraj(cfg)
    rng_new = torch.get_rng_state()
    torch.manual_seed(11)
    old = _old_construction(cfg)
    assert torch.equal(torch.get_rng_state(), rng_new)
    assert new.score is None and not any(k.startswith("score") for k in new.state_dict())
    sd_new, sd_old = new.state_dict(), old.state_dict()
    assert list(sd_new) == list(sd_old)
    assert all(torch.equal(sd_new[k], sd_old[k]) for k in sd_old)

    batch = make_batch(b=4, a=5)
    twin = MFTraj(cfg)
    twin.load_state_dict(sd_new)
    opts = [torch.optim.Adam(m.parameters(), lr=1e-3) for m in (new, twin)]
    torch.manual_seed(12)  # the VRNN's samples: the same draws for both
    out = new.train()(batch)
    rng_after = torch.get_rng_state()
    torch.manual_seed(12)
    out_twin = twin.train()(batch)
    assert torch.equal(torch.get_rng_state(), rng_after)
    assert set(out) == {"pred", "prob", "kl", "recon"} and torch.equal(out["prob"], torch.ones(4, 1))
    loss, parts = new.loss(batch, out)
    assert set(parts) == {"traj", "kl", "recon"}
    ref = _old_loss(twin, batch, out_twin)
    assert torch.equal(loss, ref)
    for opt, value in zip(opts, (loss, ref)):
        opt.zero_grad()
        value.backward()
        opt.step()
    assert all(torch.equal(a, b) for a, b in zip(new.state_dict().values(), twin.state_dict().values()))


def test_bad_config_and_too_many_agents():
    with pytest.raises(ValueError):
        ModelConfig(ablation="G")
    with pytest.raises(ValueError, match="--modes"):
        ModelConfig(n_modes=0)
    with pytest.raises(ValueError, match="score_weight"):
        ModelConfig(n_modes=6, score_weight=-1.0)
    model = build(max_agents=4).eval()
    with pytest.raises(ValueError, match="max_agents"):
        model(make_batch(a=5))


def test_numpy_batch(models):
    """The reader's numpy arrays work as they are."""
    batch = make_batch()
    with torch.no_grad():
        ref = models["F"](batch)["pred"]
        got = models["F"]({k: v.numpy() for k, v in batch.items()})["pred"]
    torch.testing.assert_close(got, ref, rtol=0, atol=0)


# The trainer uses autocast only on CUDA; on CPU, oneDNN runs a bfloat16 LSTM only where the
# processor has bfloat16 instructions (torch's own check), which CI's AMD EPYC does not.
@pytest.mark.skipif(not torch.ops.mkldnn._is_mkldnn_bf16_supported(), reason="CPU without bfloat16 support in oneDNN")
def test_cpu_autocast():
    model, batch = build(n_modes=2), make_batch(b=4, a=6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch)
        loss, _ = model.loss(batch, out)
    loss.backward()
    assert torch.isfinite(loss) and out["pred"].shape == (4, 2, FUT, 2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_autocast():
    model = build().cuda()
    batch = {k: v.cuda() for k, v in make_batch(b=4, a=6).items()}
    with torch.autocast("cuda", dtype=torch.bfloat16):
        out = model(batch)
        loss, _ = model.loss(batch, out)
    loss.backward()
    assert torch.isfinite(loss) and out["pred"].shape == (4, 1, FUT, 2)


def test_linear_residual_is_a_linear_map_of_the_target_history():
    """With the network's own output held fixed, the prediction moves linearly with the residual path."""
    model = build().eval()
    off = build(linear_residual=False).eval()
    off.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("residual.")})
    batch = make_batch(b=2, a=3)
    with torch.no_grad():
        hist = torch.where(torch.as_tensor(batch["mask"])[..., None], torch.as_tensor(batch["hist"]), 0.0)
        own = torch.cat([hist[:, 0].reshape(2, -1), torch.as_tensor(batch["mask"])[:, 0].float()], -1)
        want = off(batch)["pred"] + model.residual(own).view(2, 1, -1, 2)
        torch.testing.assert_close(model(batch)["pred"], want, rtol=0, atol=1e-5)
    # another history length is the user's data (preprocessed with other windows), not a bug: typed as input
    with pytest.raises(WindowMismatch, match=r"^model: built for 20 history steps, the batch has 19: its data was "
                                             r"preprocessed with other windows \(--history-s\)"):
        model({k: v[:, :, 1:] if k in ("hist", "disp", "rel", "feat", "mask") else v for k, v in batch.items()})
    assert issubclass(WindowMismatch, InputError)


def _dense_gcn(layer: AdaptiveGCNLayer, z: torch.Tensor, pos: torch.Tensor, am: torch.Tensor) -> torch.Tensor:
    """The adaptive GCN layer as the paper writes it, over padded [B, A, A, 2D + 2] pairs r_ij = z_i || z_j || p_ij."""
    b, a, d = z.shape
    p = pos[:, :, None] - pos[:, None]  # [B, A, A, 2]
    r = torch.cat([z[:, :, None].expand(b, a, a, d), z[:, None].expand(b, a, a, d), p], -1)
    g, h = layer.lin(r).split(d, -1)
    adj = am[:, :, None] & am[:, None] & ~torch.eye(a, dtype=torch.bool)
    return layer.norm(z + (torch.sigmoid(g) * F.softplus(h) * adj[..., None]).sum(2))


@pytest.mark.parametrize("seed", range(6))
def test_edge_gcn_equals_the_dense_pair_formula_with_its_gradients(seed, monkeypatch):
    """Over the real edges in blocks (smaller than a batch's edges here) = the padded pair tensor, values and gradients."""
    import mftraj.model.model as mm

    monkeypatch.setattr(mm, "EDGE_CHUNK", 7)
    g = torch.Generator().manual_seed(seed)
    b, a, d = 3, 1 + seed, 8
    am = torch.rand(b, a, generator=g) > 0.3
    am[:, 0] = True
    torch.manual_seed(seed)
    layer = AdaptiveGCNLayer(d, norm=bool(seed % 2)).double()
    z = torch.randn(b, a, d, generator=g, dtype=torch.float64, requires_grad=True)
    pos = torch.randn(b, a, 2, generator=g, dtype=torch.float64) * 10
    graph = Graph(am)
    assert len(graph.src) == sum(int(n) * (int(n) - 1) for n in am.sum(1))
    zn = graph.nodes(z)
    pn = graph.nodes(pos)
    got = layer(zn, pn, graph)
    want = graph.nodes(_dense_gcn(layer, z, pos, am))
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    w = torch.randn(want.shape, generator=g, dtype=torch.float64)
    grads = torch.autograd.grad((got * w).sum(), [z, *layer.parameters()])
    grads_ref = torch.autograd.grad((want * w).sum(), [z, *layer.parameters()])
    for x, y in zip(grads, grads_ref):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10)


def test_gated_messages_gradcheck(monkeypatch):
    import mftraj.model.model as mm

    monkeypatch.setattr(mm, "EDGE_CHUNK", 3)
    torch.manual_seed(0)
    n, d, e = 5, 3, 11
    args = [torch.randn(n, 2 * d, dtype=torch.float64, requires_grad=True),
            torch.randn(n, 2 * d, dtype=torch.float64, requires_grad=True),
            torch.randint(0, n, (e,)).sort().values, torch.randint(0, n, (e,))]
    assert torch.autograd.gradcheck(mm._GatedMessages.apply, args)


def test_mean_gcn_layer_is_the_row_mean_over_present_agents_and_itself():
    torch.manual_seed(0)
    b, a, d = 3, 5, 4
    am = torch.tensor([[1, 1, 0, 1, 0], [1, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    layer = MeanGCNLayer(d, norm=False)
    z = torch.randn(b, a, d)
    graph = Graph(am)
    got = graph.padded(layer(graph.nodes(z), None, graph))
    for s in range(b):
        present = am[s].nonzero()[:, 0]
        mean = z[s, present].mean(0)
        for i in present:
            torch.testing.assert_close(got[s, i], z[s, i] + F.relu(layer.lin(mean)))
    assert (got[~am] == 0).all()


def test_batch_padding_changes_no_prediction(models):
    """A sample scored alone or padded in a batch with more agents and samples: the same prediction."""
    model = models["F"]
    small, big = make_batch(b=1, a=3, seed=5, drop=0.0), make_batch(b=4, a=9, seed=6)
    big = {k: v.clone() for k, v in big.items()}
    for k in ("hist", "disp", "rel", "feat", "mask", "agent_mask"):  # sample 0 = the small one + 6 absent slots
        big[k][0] = torch.zeros_like(big[k][0])
        big[k][0, :3] = small[k][0]
    for k in ("fut", "fut_mask"):
        big[k][0] = small[k][0]
    with torch.no_grad():
        a, b = model(small, losses=False)["pred"][0], model(big, losses=False)["pred"][0]
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_a_run_recorded_before_the_loss_options_rebuilds_the_loss_it_trained():
    """A record without --winner/--score-* fields reads as the loss of its time; a user's file and the CLI get the defaults."""
    from mftraj.config import from_dict, to_dict

    record = {k: v for k, v in to_dict(ModelConfig(n_modes=6)).items()
              if k not in ("winner", "score_target", "score_temperature", "score_input", "top_weight", "scale_grad",
                           "anchor_weight")}
    old = from_dict(ModelConfig, record)
    assert (old.winner, old.score_target, old.score_temperature, old.score_input, old.top_weight,
            old.scale_grad, old.anchor_weight) == ("ade", "winner", 1.0, "context", 0.0, False, 0.0)
    fresh = from_dict(ModelConfig, {"n_modes": 6}, strict=True)
    default = ModelConfig(n_modes=6)
    assert (fresh.winner, fresh.score_target, fresh.score_temperature, fresh.score_input, fresh.anchor_weight) == (
        default.winner, default.score_target, default.score_temperature, default.score_input, 1.0)


def test_dedicated_anchor_loss_leaves_mode_0_to_the_anchor_term():
    """anchor dedicated: the winner term trains a head mode only where it wins, never mode 0 (sample 1's
    winner, trained by the anchor term alone); the loss is the same modes' loss with mode 0's
    winner share taken out."""
    batch = make_batch(b=2, a=2)
    base, zero = _final_step_off_modes(batch), torch.zeros(())
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, -1.0]])
    ce = (-torch.log_softmax(logits[0], 0)[2] - torch.log_softmax(logits[1], 0)[0]) / 2
    model = build(n_modes=3, kl_weight=0.0, recon_weight=0.0, winner="ade", anchor_weight=2.0, anchor="dedicated")
    pred = base.clone().requires_grad_()
    loss, parts = model.loss(batch, {"pred": pred, "logits": logits, "kl": zero, "recon": zero})
    # sample 0's winner (mode 2) is exact on its 20 observed steps: 0; sample 1's is mode 0: no term
    torch.testing.assert_close(parts["traj"], torch.tensor(0.0))
    torch.testing.assert_close(loss.detach(), ce + 2.0 * parts["anchor"])
    loss.backward()
    anchor_only = torch.autograd.grad(2.0 * F.smooth_l1_loss(pred[:, 0], batch["fut"], reduction="none").sum(-1)
                                      .mul(batch["fut_mask"]).sum() / batch["fut_mask"].sum(), pred)[0]
    torch.testing.assert_close(pred.grad[:, 0], anchor_only[:, 0])  # mode 0: the anchor's gradient alone
    assert pred.grad[1, 1:].abs().sum() == 0  # sample 1: its winner is mode 0, no head trains on it


def test_dedicated_anchor_heads_read_the_context_without_gradient():
    """anchor dedicated: mode 0 is a K = 1 network (same modules, same initial weights for a seed), and
    the other modes' and the scores' losses reach their own heads only, never the network before them."""
    k1 = build(seed=3, history_mlp=8)
    ded = build(seed=3, n_modes=4, anchor="dedicated", anchor_weight=1.0, history_mlp=8)
    assert ded.decoder.proj.out_features == k1.decoder.proj.out_features  # one mode's decoder
    own = k1.state_dict()
    assert all(torch.equal(v, ded.state_dict()[n]) for n, v in own.items())
    with torch.no_grad():  # the history MLPs start at zero, where no gradient reaches their first layers
        for h in (ded.history, ded.modes_history):
            h.net[-1].weight.normal_()
    ded.train()
    batch = make_batch(b=3, a=4)
    out = ded(batch)
    assert out["pred"].shape == (3, 4, FUT, 2) and out["prob"].shape == (3, 4)
    (out["pred"][:, 1:].sum() + out["logits"].sum()).backward()  # the heads' outputs alone
    heads = ("score.", "modes.", "modes_residual.", "modes_history.")
    for n, p in ded.named_parameters():
        assert (p.grad is not None and p.grad.abs().sum() > 0) == n.startswith(heads), n
    trunk, rest = ded.clip_groups()
    assert {id(p) for p in trunk} == {id(p) for n, p in ded.named_parameters() if not n.startswith(heads)}
    assert len(rest) == sum(1 for n, _ in ded.named_parameters() if n.startswith(heads))
    assert len(k1.clip_groups()) == 1 and len(build(n_modes=3).clip_groups()) == 1


def test_the_history_mlp_starts_at_zero_and_trains_beside_the_linear_residual():
    """history_mlp: the same predictions as the model without it at the start (its last layer is
    zero), its own parameters and the rest of the network in the loss's gradient, and the model
    without it keeps its parameters and their initial draws."""
    plain, mlp = build(seed=2), build(seed=2, history_mlp=8)
    assert mlp.history.net[0].in_features == 3 * H and param_counts(plain)["history"] == 0
    assert all(torch.equal(v, mlp.state_dict()[n]) for n, v in plain.state_dict().items())  # drawn after the rest
    batch = make_batch(b=3, a=4)
    plain.eval(), mlp.eval()
    torch.testing.assert_close(mlp(batch, losses=False)["pred"], plain(batch, losses=False)["pred"])
    mlp.train()
    loss, _ = mlp.loss(batch, mlp(batch))
    loss.backward()
    assert mlp.history.net[-1].weight.grad.abs().sum() > 0 and mlp.decoder.proj.weight.grad.abs().sum() > 0
    assert not any(n.startswith("history.") for n, _ in plain.named_parameters())


def test_dedicated_anchor_options_are_checked():
    """It needs the anchor term and takes no term that trains mode 0 beyond it; K = 1 records shared."""
    assert ModelConfig(anchor="dedicated").anchor == "shared"  # K = 1: no other modes
    assert ModelConfig(n_modes=6, anchor="dedicated").anchor == "dedicated"
    for bad in ({"anchor_weight": 0.0}, {"top_weight": 1.0},
                {"score_target": "mixture", "scale_grad": True}):
        with pytest.raises(Exception, match="--anchor dedicated"):
            ModelConfig(n_modes=6, anchor="dedicated", **bad)
