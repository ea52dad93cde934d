"""The mobility encoder and its dual-path triplet training (paper §III-B, docs/protocol.md §4)."""

import numpy as np
import pytest
import torch

from kinofleet.data.transitions import Transitions
from kinofleet.fleet.encoder_training import (
    EncoderTrainingConfig,
    TrajectoryEmbedder,
    VehicleTrajectories,
    _triplet,
    _TripletSampler,
    dual_path_null_mask,
    silhouette,
    train_encoder,
)
from kinofleet.models.encoder import AdaLNBlock, MobilityEncoder, MobilityEncoderConfig, TransformerBlock


def _enc(**kw):
    torch.manual_seed(0)
    return MobilityEncoder(MobilityEncoderConfig(**kw))


def test_adaln_only_in_the_last_block():
    enc = _enc()
    kinds = [type(b) for b in enc.blocks] + [type(enc.final)]
    assert kinds == [TransformerBlock, TransformerBlock, TransformerBlock, AdaLNBlock]
    assert sum(isinstance(m, AdaLNBlock) for m in enc.modules()) == 1
    simple = _enc(conditioning=False)
    assert len(simple.blocks) == 4 and not any(isinstance(m, AdaLNBlock) for m in simple.modules())
    assert not hasattr(simple, "null_embedding")


def test_zeroed_modulation_is_a_plain_block():
    torch.manual_seed(1)
    ada = AdaLNBlock(16, 4, 4, scale=0.5)
    plain = TransformerBlock(16, 4, 4)
    plain.load_state_dict({k: v for k, v in ada.state_dict().items() if not k.startswith("modulation")})
    h, e = torch.randn(3, 9, 16), torch.randn(3, 16)
    assert torch.allclose(ada(h, e), plain(h), atol=1e-6)  # zero-initialised: the identity modulation


def test_modulation_is_scaled_by_half_and_follows_the_paper():
    torch.manual_seed(2)
    ada = AdaLNBlock(16, 4, 4, scale=0.5)
    torch.nn.init.normal_(ada.modulation.weight)
    torch.nn.init.normal_(ada.modulation.bias)
    h, e = torch.randn(2, 5, 16), torch.randn(2, 16)
    b1, g1, b2, g2 = (0.5 * ada.modulation(e)).view(2, 4, 16)[:, :, None, :].unbind(1)
    # H~ = H(1+g1)+b1; H <- LN(H + Attn(H~)); H~ = H(1+g2)+b2; H <- LN(H + FFN(H~))
    ref = ada.ln1(h + ada.attention(h * (1 + g1) + b1))
    ref = ada.ln2(ref + ada.ffn(ref * (1 + g2) + b2))
    assert torch.allclose(ada(h, e), ref, atol=1e-6)
    unscaled = AdaLNBlock(16, 4, 4, scale=1.0)
    unscaled.load_state_dict(ada.state_dict())
    assert not torch.allclose(unscaled(h, e), ada(h, e), atol=1e-3)


def test_configuration_changes_the_embedding_only_when_conditional():
    enc = _enc()
    torch.nn.init.normal_(enc.final.modulation.weight)
    tokens = torch.randn(2, 16, 12)
    c1 = torch.tensor([[1.0, 0.75, 1.0]] * 2)
    c2 = torch.tensor([[3.5, 0.65, 1.6]] * 2)
    assert not torch.allclose(enc(tokens, c1), enc(tokens, c2))
    assert torch.allclose(enc(tokens, None), enc(tokens, c1, torch.ones(2, dtype=torch.bool)))


def test_null_embedding_rate():
    gen = torch.Generator().manual_seed(0)
    known = torch.ones(20000, dtype=torch.bool)
    mask = dual_path_null_mask(known, 0.1, gen)
    assert mask[:20000].all()  # the unconditional path always uses the null embedding
    assert mask[20000:].float().mean().item() == pytest.approx(0.1, abs=0.01)
    unknown = dual_path_null_mask(torch.zeros(10, dtype=torch.bool), 0.1, gen)
    assert unknown.all()  # an unknown configuration is always the null embedding


def test_triplet_loss_reference():
    a = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    p = torch.tensor([[3.0, 0.0], [0.0, 0.5]])
    n = torch.tensor([[0.0, 1.0], [10.0, 0.0]])
    # max(3 - 1 + 4, 0) = 6 and max(0.5 - 10 + 4, 0) = 0
    assert _triplet(torch.cat([a, p, n]), margin=4.0).item() == pytest.approx(3.0, abs=1e-4)


def test_silhouette_reference():
    x = np.array([[1.0, 0.0], [1.0, 0.1], [0.0, 1.0], [0.1, 1.0]])
    labels = np.array([0, 0, 1, 1])
    u = x / np.linalg.norm(x, axis=1, keepdims=True)
    d = 1 - u @ u.T
    ref = []
    for i in range(4):
        mate = {0: 1, 1: 0, 2: 3, 3: 2}[i]  # the other member of its pair
        other = [2, 3] if i < 2 else [0, 1]
        a, b = d[i, mate], d[i, other].mean()
        ref.append((b - a) / max(a, b))
    assert silhouette(x, labels) == pytest.approx(np.mean(ref), abs=1e-12)
    assert silhouette(x, np.array([0, 1, 0, 1])) < 0


def _fake_vehicle(name, level, n=3, length=40, config=(1.0, 0.75, 1.0)):
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    trajs = [
        Transitions(
            rng.normal(level, 0.1, (length, 4)), rng.normal(0, 1, (length, 2)), rng.normal(level, 0.1, (length, 6))
        )
        for _ in range(n)
    ]
    return VehicleTrajectories(name, trajs, config)


def test_triplet_sampler_draws_valid_triplets():
    vs = [_fake_vehicle("a", 0.0), _fake_vehicle("b", 5.0, config=None), _fake_vehicle("c", -5.0)]
    mean, std = np.zeros(12), np.ones(12)
    s = _TripletSampler(vs, mean, std, 8, torch.Generator().manual_seed(0))
    tokens, config, known = s.sample(64)
    assert tokens.shape == (192, 8, 12)
    level = tokens[:, :, 0].mean(1)  # each fake vehicle's state level identifies it
    va, vp, vn = (torch.round(level / 5) for level in level.chunk(3))
    assert torch.equal(va, vp) and (va != vn).all()
    assert not known[(level.round() == 5)].any()  # vehicle b has no configuration


def test_embedder_save_load_round_trip(tmp_path):
    enc = _enc()
    emb = TrajectoryEmbedder(enc, np.zeros(12), np.ones(12), window=8, training={"seed": 0})
    trajs = _fake_vehicle("a", 0.0).trajectories
    z = emb.embed(trajs, (1.0, 0.75, 1.0))
    assert z.shape == (3, 16)
    emb.save(tmp_path / "enc")
    back = TrajectoryEmbedder.load(tmp_path / "enc")
    assert np.allclose(back.embed(trajs, (1.0, 0.75, 1.0)), z, atol=1e-6)
    # a trajectory's embedding is the mean over its consecutive windows
    win, owner = emb.windows(trajs[:1])
    with torch.no_grad():
        manual = enc(win, torch.tensor([[1.0, 0.75, 1.0]] * len(win))).mean(0).numpy()
    assert np.allclose(z[0], manual, atol=1e-6)


def test_training_is_seeded_and_improves_separation():
    vs = [_fake_vehicle(n, lvl, n=4) for n, lvl in (("a", 0.0), ("b", 1.0), ("c", -1.0))]
    val = [_fake_vehicle(n + "v", lvl, n=3) for n, lvl in (("a", 0.0), ("b", 1.0), ("c", -1.0))]
    cfg = EncoderTrainingConfig(window=8, triplets=8, iterations=60, eval_interval=20, lr=1e-3)
    e1, c1 = train_encoder(vs, val, cfg, seed=3)
    e2, c2 = train_encoder(vs, val, cfg, seed=3)
    assert [r["separation"] for r in c1] == [r["separation"] for r in c2]
    z = vs[0].trajectories
    assert np.array_equal(e1.embed(z, (1.0, 0.75, 1.0)), e2.embed(z, (1.0, 0.75, 1.0)))
    assert max(r["separation"] for r in c1) > 0.5
    assert c1[-1]["loss"] < c1[0]["loss"]


def test_training_and_embedding_do_not_depend_on_the_callers_thread_count():
    """A float reduction split over more threads rounds differently, so the encoder pins its own thread
    count: the same seed gives the same encoder and embeddings whatever ``torch.set_num_threads`` says
    (``OMP_NUM_THREADS=1 kinofleet reproduce`` and a plain ``make demo`` share the knowledge base)."""
    vs = [_fake_vehicle(n, lvl, n=3, length=80) for n, lvl in (("a", 0.0), ("b", 1.0), ("c", -1.0))]
    val = [_fake_vehicle(n + "v", lvl, n=2, length=80) for n, lvl in (("a", 0.0), ("b", 1.0), ("c", -1.0))]
    cfg = EncoderTrainingConfig(window=32, triplets=64, iterations=6, eval_interval=3, lr=1e-3)
    before = torch.get_num_threads()
    out = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            emb, curve = train_encoder(vs, val, cfg, seed=1)
            out.append((emb.encoder.state_dict(), emb.embed(vs[0].trajectories, (1.0, 0.75, 1.0)), curve))
    finally:
        torch.set_num_threads(before)
    (w1, z1, c1), (w2, z2, c2) = out
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    assert np.array_equal(z1, z2) and [r["separation"] for r in c1] == [r["separation"] for r in c2]
