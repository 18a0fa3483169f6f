"""PRISE networks, tokenizer, labels and the acting chain (torchrl_skills.modules.prise)."""
import random

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import step_mdp

from torchrl_skills import keys
from torchrl_skills.modules.prise import (
    PRISE_CODE, PRISE_CODE_BUFFER, PRISE_HISTORY, PRISE_LATENT, PRISE_REFILL, PRISE_TOKEN, CausalHistoryEncoder,
    CodeBufferModule, CodeTokenizer, HistoryModule, PriseModelConfig, VectorQuantizer, _example_batch,
    longest_prefix_tokens, make_prise_actor, make_prise_model,
)


def tiny_config(**kw):
    base = dict(image_keys=(), latent_dim=8, history=3, transformer_layers=1, transformer_heads=2, transformer_ff=16,
                hidden_dim=16, decoder_hidden=(16,), token_hidden=(16,), n_components=2, num_codes=4)
    return PriseModelConfig(**(base | kw))


def random_sequences(n=12, num_codes=4, seed=0):
    rng = random.Random(seed)
    motifs = [[0, 1, 2], [3, 3], [1, 0]]
    out = []
    for _ in range(n):
        s = []
        while len(s) < 20:
            s += rng.choice(motifs) if rng.random() < 0.8 else [rng.randrange(num_codes)]
        out.append(s)
    return out


# ------------------------------------------------------------------ quantiser
def test_quantizer_matches_direct_computation_and_straight_through():
    torch.manual_seed(0)
    vq = VectorQuantizer(5, 3)
    u = torch.randn(4, 6, 3, requires_grad=True)
    u_q, idx, e = vq(u)
    w = vq.codebook.weight.detach()
    for b in range(4):
        for t in range(6):
            d = [float(((u.detach()[b, t] - w[c]) ** 2).sum()) for c in range(5)]
            assert idx[b, t].item() == min(range(5), key=d.__getitem__)
    torch.testing.assert_close(u_q, w[idx])
    # straight-through: d(g . u_q)/du = g, and no codebook gradient through u_q
    g = torch.randn_like(u)
    (u_q * g).sum().backward()
    torch.testing.assert_close(u.grad, g)
    assert vq.codebook.weight.grad is None or vq.codebook.weight.grad.abs().sum() == 0
    # codebook and commitment terms against the VQ-VAE formulas, and where their gradients go
    u.grad = None
    codebook, commit = vq.losses(u, e)
    torch.testing.assert_close(codebook, ((u.detach() - w[idx]) ** 2).mean(-1))
    torch.testing.assert_close(commit, ((u.detach() - w[idx]) ** 2).mean(-1))
    commit.sum().backward(retain_graph=True)
    torch.testing.assert_close(u.grad, 2 * (u.detach() - w[idx]) / 3)
    assert vq.codebook.weight.grad is None or vq.codebook.weight.grad.abs().sum() == 0
    u.grad = None
    codebook.sum().backward()
    assert u.grad is None or u.grad.abs().sum() == 0
    direct = torch.zeros_like(w)
    for b in range(4):
        for t in range(6):
            direct[idx[b, t]] += 2 * (w[idx[b, t]] - u.detach()[b, t]) / 3
    torch.testing.assert_close(vq.codebook.weight.grad, direct)


def test_quantizer_errors():
    with pytest.raises(ValueError, match="num_codes"):
        VectorQuantizer(0, 3)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        VectorQuantizer(2, 3).nearest(torch.zeros(2, 4))


# ------------------------------------------------------------------ history transformer
def test_history_window_is_causal_and_limited():
    torch.manual_seed(0)
    net = CausalHistoryEncoder(4, 8, history=3, num_layers=2, num_heads=2, ff_dim=16)
    x = torch.randn(1, 7, 4)
    z = net.sequence(x)
    x2 = x.clone()
    x2[0, 2] += 1.0  # step 2 is in the windows of steps 2, 3, 4 only
    z2 = net.sequence(x2)
    changed = [(z2[0, t] - z[0, t]).abs().max().item() > 1e-6 for t in range(7)]
    assert changed == [False, False, True, True, True, False, False]
    assert torch.isfinite(z).all()


def test_history_step_mode_matches_sequence_mode_and_resets():
    from torchrl.modules import set_recurrent_mode

    torch.manual_seed(0)
    h = HistoryModule(CausalHistoryEncoder(4, 8, history=3, num_layers=1, num_heads=2, ff_dim=16))
    feat = torch.randn(2, 6, 4)
    with set_recurrent_mode(True):
        z_seq = h(TensorDict({keys.FEATURE: feat}, [2, 6]))[PRISE_LATENT]
    td = TensorDict({keys.FEATURE: feat[:, 0], keys.IS_INIT: torch.ones(2, 1, dtype=torch.bool)}, [2])
    # garbage in the carried state must be ignored at is_init
    td[PRISE_HISTORY] = torch.randn(2, 2, 4)
    steps = []
    for t in range(6):
        td = h(td)
        steps.append(td[PRISE_LATENT])
        if t < 5:
            td = step_mdp(td.set(("next", keys.FEATURE), feat[:, t + 1]), keep_other=False)
            td[keys.IS_INIT] = torch.zeros(2, 1, dtype=torch.bool)
    torch.testing.assert_close(torch.stack(steps, 1), z_seq)


def test_history_set_keys_nested_and_errors():
    h = HistoryModule(CausalHistoryEncoder(4, 8, history=2, num_layers=1, num_heads=2, ff_dim=8))
    assert h.set_keys(latent=("my", "z"), feature=("my", "feat")) is h
    out = h(TensorDict({("my", "feat"): torch.zeros(3, 4)}, [3]))
    assert out["my", "z"].shape == (3, 8)
    with pytest.raises(KeyError, match="unknown key name 'nope'"):
        h.set_keys(nope="x")
    with pytest.raises(KeyError, match="feature"):
        h(TensorDict({}, [3]))
    with pytest.raises(ValueError, match="history must be >= 1"):
        CausalHistoryEncoder(4, 8, history=0)
    with pytest.raises(ValueError, match="multiple of num_heads"):
        CausalHistoryEncoder(4, 6, num_heads=4)


# ------------------------------------------------------------------ BPE
def test_bpe_round_trip_and_save_load(tmp_path):
    seqs = random_sequences()
    tok = CodeTokenizer.train(seqs, num_codes=4, vocab_size=30, min_frequency=2, max_token_length=5)
    codes, lengths = tok.token_table()
    assert 4 < tok.vocab_size <= 30 and int(lengths.max()) <= 5
    assert any(int(n) > 1 for n in lengths)  # something was merged
    for s in seqs + [[3], [2, 2, 2, 2, 2, 2, 1]]:  # training data and unseen sequences
        ids = tok.encode(s)
        assert tok.decode(ids) == s
        assert sum(int(lengths[i]) for i in ids) == len(s)
        assert len(ids) <= len(s)
    for v in range(tok.vocab_size):  # the table says what each token decodes to
        assert tok.decode([v]) == codes[v, : lengths[v]].tolist()
    assert (codes[lengths.unsqueeze(-1) <= torch.arange(codes.shape[1])] == -1).all()
    path = tok.save(tmp_path / "t" / "tokenizer.json")
    again = CodeTokenizer.load(path)
    assert again.num_codes == 4 and again.vocab_size == tok.vocab_size
    assert all(again.encode(s) == tok.encode(s) for s in seqs)


def test_bpe_errors(tmp_path):
    with pytest.raises(ValueError, match="vocab_size=3 must be >= num_codes=4"):
        CodeTokenizer.train([[0, 1]], num_codes=4, vocab_size=3)
    with pytest.raises(ValueError, match=r"outside \[0, 4\)"):
        CodeTokenizer.train([[0, 7]], num_codes=4, vocab_size=10)
    with pytest.raises(ValueError, match="no code sequence"):
        CodeTokenizer.train([[]], num_codes=4, vocab_size=10)
    with pytest.raises(FileNotFoundError, match="pretrain-prise"):
        CodeTokenizer.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a PRISE tokenizer"):
        CodeTokenizer.load(tmp_path / "bad.json")


def test_labels_are_longest_prefix_tokens():
    seqs = random_sequences(n=8, seed=1)
    tok = CodeTokenizer.train(seqs, num_codes=4, vocab_size=25, min_frequency=2, max_token_length=6)
    table, lengths = tok.token_table()
    vocab = {v: tuple(table[v, : lengths[v]].tolist()) for v in range(tok.vocab_size)}
    T = max(len(s) for s in seqs) + 2
    codes = torch.zeros(len(seqs), T, dtype=torch.long)
    mask = torch.zeros(len(seqs), T, dtype=torch.bool)
    for b, s in enumerate(seqs):
        codes[b, : len(s)], mask[b, : len(s)] = torch.tensor(s), True
        codes[b, len(s):] = 3  # padding codes that would extend a token if they counted
    labels = longest_prefix_tokens(codes, table, lengths, mask)
    for b, s in enumerate(seqs):
        for t in range(T):
            if t >= len(s):
                assert labels[b, t] == -1
                continue
            best = max((v for v, c in vocab.items() if tuple(s[t:t + len(c)]) == c), key=lambda v: len(vocab[v]))
            assert labels[b, t].item() == best
            assert tok.decode([labels[b, t].item()]) == s[t:t + len(vocab[best])]
    # PRISE's own label: the first BPE token of the suffix, always a prefix of it
    for s in seqs[:3]:
        first = tok.first_tokens(s)
        assert first == [tok.encode(s[t:])[0] for t in range(len(s))]
        assert all(s[t:t + len(vocab[v])] == list(vocab[v]) for t, v in enumerate(first))


# ------------------------------------------------------------------ acting
def test_code_buffer_pops_one_code_per_step_and_refills_when_empty():
    table = torch.tensor([[0, -1, -1], [1, 2, 3], [2, 0, -1]])
    buf = CodeBufferModule(table)
    chosen = [1, 0, 0, 2, 1, 1, 0, 2, 2]  # the policy's token at each step (used only on refill)
    td = TensorDict({keys.IS_INIT: torch.ones(1, 1, dtype=torch.bool)}, [1])
    got, refills = [], []
    for t, tok in enumerate(chosen):
        td[PRISE_TOKEN] = torch.tensor([tok])
        td = buf(td)
        got.append(td[PRISE_CODE].item())
        refills.append(td[PRISE_REFILL].item())
        td = step_mdp(td, keep_other=False)
        td[keys.IS_INIT] = torch.tensor([[t == 5]])  # a new episode starts at step 6
    # direct simulation of the buffer
    expect_codes, expect_refill, queue = [], [], []
    for t, tok in enumerate(chosen):
        if t == 6:
            queue = []
        expect_refill.append(not queue)
        if not queue:
            queue = [c for c in table[tok].tolist() if c >= 0]
        expect_codes.append(queue.pop(0))
    assert got == expect_codes and refills == expect_refill
    assert refills == [True, False, False, True, False, True, True, True, False]
    assert got == [1, 2, 3, 2, 0, 1, 0, 2, 0]


def test_actor_in_env_rollout_follows_its_tokens():
    from torchrl.envs import ToyVLAEnv, TransformedEnv

    torch.manual_seed(0)
    model = make_prise_model(tiny_config())
    tok = CodeTokenizer.train(random_sequences(), num_codes=4, vocab_size=20, min_frequency=2, max_token_length=4)
    model.add_token_policy(tok)
    actor = make_prise_actor(model)
    primer = actor.make_tensordict_primer()
    assert isinstance(primer, TensorDictPrimer)
    assert set(primer.primers.keys(True, True)) == {PRISE_HISTORY, ("recurrent_state", "prise_history_mask"),
                                                    PRISE_CODE_BUFFER}
    env = TransformedEnv(ToyVLAEnv(action_dim=7, state_dim=9), actor.make_primers())
    with torch.no_grad():
        data = env.rollout(12, actor, break_when_any_done=False)
    assert data[keys.ACTION].shape == (12, 7)
    assert data[PRISE_REFILL][0].item()  # an episode starts with an empty buffer
    table, lengths = tok.token_table()
    stream = []
    for t in range(12):  # the codes played are the concatenation of the tokens taken at refills
        if data[PRISE_REFILL][t]:
            assert not stream, f"refilled at {t} with codes {stream} left"
            stream = table[data[PRISE_TOKEN][t], : lengths[data[PRISE_TOKEN][t]]].tolist()
        assert data[PRISE_CODE][t].item() == stream.pop(0)


def test_collector_drives_the_actor():
    from torchrl.collectors import Collector
    from torchrl.envs import ToyVLAEnv, TransformedEnv

    torch.manual_seed(0)
    model = make_prise_model(tiny_config())
    model.add_token_policy(CodeTokenizer.train(random_sequences(), num_codes=4, vocab_size=20, min_frequency=2))
    actor = make_prise_actor(model)
    env = TransformedEnv(ToyVLAEnv(action_dim=7, state_dim=9), actor.make_primers())
    collector = Collector(env, actor, frames_per_batch=10, total_frames=10)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch[keys.ACTION].shape == (10, 7) and batch[PRISE_REFILL][0]
    # the buffer written at step t is the one read at step t + 1
    torch.testing.assert_close(batch["next", *PRISE_CODE_BUFFER][:-1], batch[PRISE_CODE_BUFFER][1:])


def test_model_errors():
    model = make_prise_model(tiny_config())
    with pytest.raises(ValueError, match="no token policy"):
        make_prise_actor(model)
    tok = CodeTokenizer.train([[0, 1, 2, 0, 1]], num_codes=3, vocab_size=5, min_frequency=1)
    with pytest.raises(ValueError, match="the tokenizer has 3 codes, the model 4"):
        model.add_token_policy(tok)
    with pytest.raises(ValueError, match="multiple of"):
        tiny_config(latent_dim=9)
    with pytest.raises(ValueError, match="camera"):
        tiny_config(camera="vit")
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        model.latents(_example_batch(2, 3)[:, 0])


def test_model_checkpoint_round_trip_with_token_policy():
    import dataclasses

    model = make_prise_model(tiny_config())
    model.add_token_policy(CodeTokenizer.train(random_sequences(), num_codes=4, vocab_size=12, min_frequency=2))
    again = make_prise_model(PriseModelConfig(**dataclasses.asdict(model.config)))
    again.load_state_dict(model.state_dict())
    torch.testing.assert_close(again.token_codes, model.token_codes)
    td = _example_batch(2, 4)
    torch.testing.assert_close(again.infer_codes(td.copy())[PRISE_CODE], model.infer_codes(td.copy())[PRISE_CODE])
