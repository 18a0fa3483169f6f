import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs import ToyVLAEnv, TransformedEnv, step_mdp
from torchrl.modules import set_recurrent_mode

from torchrl_skills import keys
from torchrl_skills.modules.skills import (
    ACTION_LOC,
    ACTION_LOGITS,
    HIDDEN_PI_K,
    POSTERIOR_LOC,
    POSTERIOR_LOGITS,
    POSTERIOR_SCALE,
    POSTERIOR_SET_INDEX,
    PRIOR_LOC,
    PRIOR_LOGITS,
    SkillModelConfig,
    Subpolicy,
    SubpolicyModule,
    VariationalNetwork,
    make_skill_actor,
    make_skill_model,
    masked_mean,
)
from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config


def _model(**kw):
    torch.manual_seed(0)
    return make_skill_model(tiny_skill_config(**kw))


def _sequence(model, td):
    model.encoder(td)
    model.q(td)
    with set_recurrent_mode(True):
        model.pi_k(td)
        model.pi_z(td)
    return td


def test_sequence_output_shapes():
    model = _model()
    cfg = model.config
    td = _sequence(model, tiny_skill_batch(3, 6, config=cfg))
    K, Z = cfg.num_skills, cfg.param_dim
    assert td[POSTERIOR_LOGITS].shape == (3, 6, K)
    assert td[POSTERIOR_LOC].shape == td[POSTERIOR_SCALE].shape == (3, 6, K, Z)
    assert td[PRIOR_LOGITS].shape == (3, 6, K) and td[PRIOR_LOC].shape == (3, 6, K, Z)
    assert (td[POSTERIOR_SCALE] > 0).all()
    assert td[POSTERIOR_SET_INDEX].dtype == torch.int64


def test_q_params_are_one_per_skill_and_episode_and_ignore_padding():
    model = _model()
    td = _sequence(model, tiny_skill_batch(3, 6, config=model.config, lengths=[6, 4, 2]))
    loc = td[POSTERIOR_LOC]
    for b, L in enumerate([6, 4, 2]):
        assert torch.allclose(loc[b, :L], loc[b, :1].expand(L, -1, -1))
    # padded values change nothing in the valid outputs of q
    td2 = tiny_skill_batch(3, 6, config=model.config, lengths=[6, 4, 2])
    td2[keys.IMAGE][1, 4:] = 0
    td2[keys.STATE][1, 4:] = 1e3
    td2[keys.ACTION][2, 2:] = 7.0
    td2 = _sequence(model, td2)
    m = td[keys.MASK]
    assert torch.allclose(td2[POSTERIOR_LOGITS][m], td[POSTERIOR_LOGITS][m], atol=1e-5)
    assert torch.allclose(td2[POSTERIOR_LOC][m], loc[m], atol=1e-5)


def test_n_param_sets_split_episode_in_chunks():
    torch.manual_seed(0)
    q = VariationalNetwork(5, 3, 2, hidden_size=8, num_layers=1, head_hidden=(8,), n_param_sets=2, scale="learned")
    x = torch.randn(2, 8, 5)
    mask = torch.arange(8) < torch.tensor([[8], [5]])
    logits, loc, scale, idx = q(x, mask)
    assert idx[0].tolist() == [0, 0, 0, 0, 1, 1, 1, 1]
    assert idx[1, :5].tolist() == [0, 0, 0, 1, 1]  # floor(t * 2 / 5)
    assert torch.allclose(loc[0, 0], loc[0, 3]) and torch.allclose(loc[0, 4], loc[0, 7])
    assert not torch.allclose(loc[0, 0], loc[0, 4])
    # the set mean is the masked mean of the per-step head over the chunk
    h, _ = q.gru(x[1:, :5])
    raw = q.param_head(h).unflatten(-1, (3, 4))
    assert torch.allclose(loc[1, 0], raw[0, :3, :, :2].mean(0), atol=1e-5)
    assert torch.allclose(loc[1, 4], raw[0, 3:5, :, :2].mean(0), atol=1e-5)


def test_q_rejects_non_prefix_mask():
    q = VariationalNetwork(5, 3, 2, hidden_size=8, num_layers=1, head_hidden=())
    with pytest.raises(ValueError, match="prefix"):
        q(torch.zeros(1, 4, 5), torch.tensor([[True, False, True, True]]))


@pytest.mark.parametrize("variant", ["lstm", "markov"])
def test_subpolicy_information_hierarchy(variant):
    """π^A never reads pixels or the task: changing them changes π^K but not π^A."""
    model = _model(subpolicy=variant)
    cfg = model.config
    td = tiny_skill_batch(2, 5, config=cfg)
    z = torch.randn(2, 5, cfg.param_dim)
    assert set(model.pi_a.in_keys).isdisjoint({keys.IMAGE, keys.WRIST_IMAGE, keys.TASK_ID, keys.TASK_EMBEDDING, keys.FEATURE})

    def run(td):
        td = td.clone()
        model.encoder(td)
        td[keys.SKILL_PARAM] = z
        with set_recurrent_mode(True):
            model.pi_k(td)
            model.pi_a(td)
        return td

    a = run(td)
    other = td.clone()
    other[keys.IMAGE] = 255 - other[keys.IMAGE]
    other[keys.TASK_ID] = (other[keys.TASK_ID] + 1) % cfg.num_tasks
    b = run(other)
    assert not torch.allclose(a[PRIOR_LOGITS], b[PRIOR_LOGITS])
    assert torch.equal(a[ACTION_LOC], b[ACTION_LOC]) and torch.equal(a[ACTION_LOGITS], b[ACTION_LOGITS])
    other[keys.STATE] = other[keys.STATE] + 1
    c = run(other)
    assert not torch.allclose(a[ACTION_LOC], c[ACTION_LOC])


def test_subpolicy_per_skill_z_matches_single_z():
    torch.manual_seed(0)
    pia = Subpolicy(9, 2, variant="lstm", num_skills=3, skill_embed_dim=2, lstm_hidden=8, mlp_hidden=(8,), n_components=2)
    s, z = torch.randn(2, 4, 9), torch.randn(2, 4, 3, 2)
    k_all = torch.arange(3).expand(2, 4, 3)
    (lg, loc, sc, gr), _ = pia(s, z, k_all)
    for k in range(3):
        (lg1, loc1, _, gr1), _ = pia(s, z[..., k, :], torch.full((2, 4), k))
        assert torch.allclose(loc[..., k, :, :], loc1, atol=1e-6) and torch.allclose(gr[..., k, :], gr1, atol=1e-6)
    with pytest.raises(ValueError, match="skill index"):
        pia(s, z)


def test_acting_matches_training():
    """Step-by-step acting with the carried state gives the sequence-mode π^K logits, π^Z loc and π^A params."""
    model = _model()
    cfg = model.config
    td = tiny_skill_batch(2, 7, config=cfg)
    seq = _sequence(model, td.clone())
    z = torch.randn(2, 7, cfg.param_dim)
    k = torch.randint(0, cfg.num_skills, (2, 7))
    seq[keys.SKILL_PARAM] = z
    with set_recurrent_mode(True):
        model.pi_a(seq)
    cur = td[:, 0].clone()
    for t in range(7):
        cur = model.encoder(cur)
        model.pi_k(cur)
        model.pi_z(cur)
        cur[keys.SKILL_PARAM] = z[:, t]
        cur[keys.SKILL_INDEX] = k[:, t]
        model.pi_a(cur)
        assert torch.allclose(cur[PRIOR_LOGITS], seq[PRIOR_LOGITS][:, t], atol=1e-5), t
        assert torch.allclose(cur[PRIOR_LOC], seq[PRIOR_LOC][:, t], atol=1e-5), t
        assert torch.allclose(cur[ACTION_LOC], seq[ACTION_LOC][:, t], atol=1e-5), t
        if t + 1 < 7:
            nxt = td[:, t + 1].clone()
            nxt[keys.RECURRENT_STATE] = cur["next", keys.RECURRENT_STATE]
            cur = nxt


def test_is_init_resets_the_carried_state():
    model = _model()
    step = tiny_skill_batch(2, 1, config=model.config)[:, 0]
    first = model.pi_k(model.encoder(step.clone()))
    again = step.clone()
    again[HIDDEN_PI_K] = torch.randn_like(first["next", *HIDDEN_PI_K])
    again[keys.IS_INIT] = torch.ones(2, 1, dtype=torch.bool)
    assert torch.allclose(model.pi_k(model.encoder(again))[PRIOR_LOGITS], first[PRIOR_LOGITS])
    again[keys.IS_INIT] = torch.zeros(2, 1, dtype=torch.bool)
    assert not torch.allclose(model.pi_k(model.encoder(again))[PRIOR_LOGITS], first[PRIOR_LOGITS])


def test_actor_deterministic_and_random_modes():
    model = _model()
    step = tiny_skill_batch(4, 1, config=model.config)[:, 0]
    actor = make_skill_actor(model, deterministic=True)
    a1, a2 = actor(step.clone()), actor(step.clone())
    assert torch.equal(a1[keys.ACTION], a2[keys.ACTION])
    assert torch.equal(a1[keys.SKILL_INDEX], a1[PRIOR_LOGITS].argmax(-1))
    assert torch.equal(a1[keys.SKILL_PARAM], a1[PRIOR_LOC][torch.arange(4), a1[keys.SKILL_INDEX]])
    assert set(a1[keys.ACTION][:, -1].tolist()) <= {-1.0, 1.0}
    torch.manual_seed(1)
    with set_interaction_type(InteractionType.RANDOM):
        r = actor(step.clone())
    assert not torch.equal(r[keys.ACTION], a1[keys.ACTION])


def test_actor_runs_in_env_rollout():
    env = ToyVLAEnv()
    cfg = tiny_skill_config(state_dim=6, subpolicy_state_dim=6, arm_dim=3, num_tasks=0)
    torch.manual_seed(0)
    model = make_skill_model(cfg)
    actor = make_skill_actor(model)
    env = TransformedEnv(env, actor.make_primers())
    roll = env.rollout(8, actor, break_when_any_done=False)
    assert roll[keys.ACTION].shape == (8, 4)
    # the state written at t is the one read at t + 1
    assert torch.equal(roll["next", *HIDDEN_PI_K][:-1], roll[HIDDEN_PI_K][1:])
    assert roll[keys.IS_INIT][0].all() and (roll[HIDDEN_PI_K][0] == 0).all()


def test_torchrl_collector_drives_the_actor():
    """torchrl's Collector builds the env transforms from the actor's primers: every module must return a
    transform (a module without state gives an empty Compose), else construction fails."""
    from torchrl.collectors import Collector

    cfg = tiny_skill_config(state_dim=6, subpolicy_state_dim=6, arm_dim=3, num_tasks=0)
    torch.manual_seed(0)
    model = make_skill_model(cfg)
    actor = make_skill_actor(model)
    assert model.pi_a.make_tensordict_primer() is not None  # the Markov π^A carries no state
    env = TransformedEnv(ToyVLAEnv(), actor.make_primers())
    collector = Collector(env, actor, frames_per_batch=6, total_frames=12)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 2 and batches[0][keys.ACTION].shape[-1] == 4
    assert batches[0][keys.SKILL_INDEX].dtype == torch.int64


def test_pinned_acting_modes():
    """skill= / param= / action= pin a choice whatever the interaction type."""
    from tensordict.nn import InteractionType, set_interaction_type

    model = _model()
    td = tiny_skill_batch(batch=64, time=1, config=model.config)[:, 0]
    with set_interaction_type(InteractionType.RANDOM):
        a1 = make_skill_actor(model, skill="mode", param="mode", action="mode")(td.clone())
        a2 = make_skill_actor(model, skill="mode", param="mode", action="mode")(td.clone())
    torch.testing.assert_close(a1[keys.ACTION], a2[keys.ACTION])
    torch.testing.assert_close(a1[keys.SKILL_PARAM], a1[keys.SKILL_LOC])
    with set_interaction_type(InteractionType.DETERMINISTIC):
        s1 = make_skill_actor(model, action="sample")(td.clone())
        det = make_skill_actor(model)(td.clone())
    assert not torch.allclose(s1[keys.ACTION][:, :-1], det[keys.ACTION][:, :-1])
    torch.testing.assert_close(s1[keys.SKILL_PARAM], det[keys.SKILL_PARAM])
    with pytest.raises(ValueError, match="mode"):
        make_skill_actor(model, action="argmax")


def test_set_keys_nested_on_modules():
    model = _model()
    model.pi_k.set_keys(logits=("mine", "k_logits"), feature=("enc", "f"))
    model.encoder.set_keys(feature=("enc", "f"))
    td = model.encoder(tiny_skill_batch(2, 1, config=model.config)[:, 0])
    out = model.pi_k(td)
    assert out["mine", "k_logits"].shape == (2, model.config.num_skills)
    with pytest.raises(KeyError, match="unknown key name"):
        model.pi_k.set_keys(nope="x")
    pia = SubpolicyModule(Subpolicy(9, 2, variant="markov", mlp_hidden=(4,), n_components=1))
    pia.set_keys(state=("robot", "joints"))
    with pytest.raises(KeyError, match="robot"):
        pia(TensorDict({keys.SKILL_PARAM: torch.zeros(2, 2)}, [2]))


def test_config_validation_and_paper_defaults():
    cfg = SkillModelConfig()
    # the paper's sizes, except Z = 4 and the LSTM π^A, chosen on the pretraining tasks' closed loop (issue 24)
    assert (cfg.num_skills, cfg.param_dim, cfg.q_hidden, cfg.q_layers, cfg.lstm_hidden) == (10, 8, 1024, 2, 1024)
    assert cfg.subpolicy == "lstm"
    assert cfg.action_dim == 7
    with pytest.raises(ValueError, match="subpolicy"):
        SkillModelConfig(subpolicy="gru")
    with pytest.raises(ValueError, match="num_skills"):
        SkillModelConfig(num_skills=0)
    with pytest.raises(ValueError, match="film"):
        SkillModelConfig(film=True)
    with pytest.raises(ValueError, match="not both"):
        SkillModelConfig(num_tasks=3, task_embedding_dim=4)


def test_masked_mean_ignores_non_finite_padding():
    x = torch.tensor([[1.0, 2.0, float("nan")]])
    assert masked_mean(x, torch.tensor([[True, True, False]]), -1).item() == 1.5


def test_prev_action_option_acting_matches_training_and_rollout():
    """With prior_prev_action=True, π^K/π^Z read a_{t-1}; the actor carries it and matches the sequence pass."""
    model = _model(prior_prev_action=True)
    cfg = model.config
    td = tiny_skill_batch(2, 6, config=cfg)
    seq = _sequence(model, td.clone())
    # a_{t-1} matters: changing the action at t = 2 changes π^K from t = 3 on, not before
    other = td.clone()
    other[keys.ACTION][:, 2] = -other[keys.ACTION][:, 2]
    seq2 = _sequence(model, other)
    assert torch.allclose(seq2[PRIOR_LOGITS][:, :3], seq[PRIOR_LOGITS][:, :3])
    assert not torch.allclose(seq2[PRIOR_LOGITS][:, 3], seq[PRIOR_LOGITS][:, 3])
    actor = make_skill_actor(model, deterministic=True)
    cur = td[:, 0].clone()
    for t in range(6):
        actor(cur)
        assert torch.allclose(cur[PRIOR_LOGITS], seq[PRIOR_LOGITS][:, t], atol=1e-5), t
        assert torch.allclose(cur[PRIOR_LOC], seq[PRIOR_LOC][:, t], atol=1e-5), t
        if t + 1 < 6:
            nxt = td[:, t + 1].clone()
            nxt[keys.RECURRENT_STATE] = cur["next", keys.RECURRENT_STATE]
            # teacher forcing: the demo action at t is what the next step must read
            nxt[keys.RECURRENT_STATE, "prev_action"] = td[keys.ACTION][:, t]
            cur = nxt
    small = tiny_skill_config(state_dim=6, subpolicy_state_dim=6, arm_dim=3, num_tasks=0, prior_prev_action=True)
    m2 = make_skill_model(small)
    a2 = make_skill_actor(m2)
    env = TransformedEnv(ToyVLAEnv(), a2.make_primers())
    roll = env.rollout(5, a2, break_when_any_done=False)
    assert torch.equal(roll[keys.RECURRENT_STATE, "prev_action"][1:], roll[keys.ACTION][:-1])
    assert (roll[keys.RECURRENT_STATE, "prev_action"][0] == 0).all()


def test_memoryless_priors_read_only_the_current_step_and_act_as_they_train():
    """prior_memory=False: π^K / π^Z at step t depend on the step-t feature alone (changing earlier steps changes
    nothing at t), carry no recurrent state, and the acting chain gives their sequence-mode outputs."""
    model = _model(prior_memory=False)
    cfg = model.config
    assert model.pi_k.hidden_specs() == {} and model.pi_z.hidden_specs() == {}
    td = tiny_skill_batch(2, 6, config=cfg)
    seq = _sequence(model, td.clone())
    other = td.clone()
    other[keys.STATE][:, :3] = torch.randn(2, 3, cfg.state_dim)  # the past differs, step 3 onwards is the same
    seq2 = _sequence(model, other)
    assert torch.allclose(seq[PRIOR_LOGITS][:, 3:], seq2[PRIOR_LOGITS][:, 3:], atol=1e-6)
    assert not torch.allclose(seq[PRIOR_LOGITS][:, :3], seq2[PRIOR_LOGITS][:, :3])
    for t in range(6):
        cur = model.encoder(td[:, t].clone())
        model.pi_k(cur)
        model.pi_z(cur)
        assert torch.allclose(cur[PRIOR_LOGITS], seq[PRIOR_LOGITS][:, t], atol=1e-5)
        assert torch.allclose(cur[PRIOR_LOC], seq[PRIOR_LOC][:, t], atol=1e-5)
        assert ("next", *HIDDEN_PI_K) not in cur.keys(True)
    actor = make_skill_actor(model, deterministic=True)
    assert actor(td[:, 0].clone())[keys.ACTION].shape == (2, 7)


def test_object_cue_is_an_opt_in_deviation_that_reads_the_object_state():
    """subpolicy_object_cue (off by default, a deviation from the paper): the LSTM π^A then reads the object
    state, and its step-by-step acting equals its sequence mode; without it π^A does not see the object."""
    plain = _model(subpolicy="lstm", object_state_dim=5)
    cued = _model(subpolicy="lstm", object_state_dim=5, subpolicy_object_cue=True)
    assert keys.OBJECT_STATE not in plain.pi_a.in_keys and keys.OBJECT_STATE in cued.pi_a.in_keys
    td = tiny_skill_batch(2, 5, config=cued.config)
    z = torch.randn(2, 5, cued.config.param_dim)
    moved = td.clone()
    moved[keys.OBJECT_STATE] = moved[keys.OBJECT_STATE] + 1.0

    def loc(model, batch):
        batch = batch.clone()
        batch[keys.SKILL_PARAM] = z
        with set_recurrent_mode(True):
            model.pi_a(batch)
        return batch[ACTION_LOC]

    assert torch.equal(loc(plain, td), loc(plain, moved))
    seq = loc(cued, td)
    assert not torch.allclose(seq, loc(cued, moved))
    # step mode, carrying the LSTM state, gives the sequence-mode outputs
    state = None
    for t in range(5):
        step = TensorDict({keys.STATE: td[keys.STATE][:, t], keys.OBJECT_STATE: td[keys.OBJECT_STATE][:, t],
                           keys.SKILL_PARAM: z[:, t], keys.IS_INIT: torch.full((2, 1), t == 0)}, [2])
        if state is not None:
            step[keys.RECURRENT_STATE] = state
        out = cued.pi_a(step)
        assert torch.allclose(out[ACTION_LOC], seq[:, t], atol=1e-5), t
        state = out["next", keys.RECURRENT_STATE]
    with pytest.raises(ValueError, match="subpolicy_object_cue needs subpolicy='lstm' and object_state_dim > 0"):
        tiny_skill_config(subpolicy="markov", object_state_dim=5, subpolicy_object_cue=True)
    with pytest.raises(ValueError, match="object_state_dim=0"):
        tiny_skill_config(subpolicy="lstm", subpolicy_object_cue=True)
