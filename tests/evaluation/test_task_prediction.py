import pytest
import torch

from torchrl_skills import keys
from torchrl_skills.evaluation.task_prediction import (
    TaskClassifier, compressed_features, episode_folds, predict_tasks, proprio_history, split_episodes,
    step_features, task_prediction_metrics, train_classifier,
)
from torchrl_skills.modules.skill_model import POSTERIOR_PARAM
from torchrl_skills.modules.skills import make_skill_model
from torchrl_skills.testing import make_dataset
from torchrl_skills.testing.data import write_task_demos
from torchrl_skills.testing.nets import tiny_skill_config


def _write(root, num_tasks, per_task, *, separable, T=20):
    return write_task_demos(root, num_tasks, per_task, separable=separable, T=T)


def test_folds_are_stratified_and_seeded():
    tasks = [0] * 7 + [1] * 5 + [2] * 10
    f = episode_folds(tasks, 5, seed=3)
    assert torch.equal(f, episode_folds(tasks, 5, seed=3))
    assert not torch.equal(f, episode_folds(tasks, 5, seed=4))
    t = torch.tensor(tasks)
    for k, n in ((0, 7), (1, 5), (2, 10)):
        counts = torch.bincount(f[t == k], minlength=5)
        assert counts.sum() == n and counts.max() - counts.min() <= 1


def test_split_never_shares_an_episode(tmp_path):
    ds = make_dataset(tmp_path / "d", num_episodes=9, num_tasks=3, image_keys=())
    train, test = split_episodes(ds.episode_task_ids, num_folds=3, fold=1, seed=0)
    assert sorted(train + test) == list(range(9)) and not set(train) & set(test)
    assert sorted(ds.episode_task_ids[i] for i in test) == [0, 1, 2]  # one held-out demo per task
    f = step_features(ds, "proprio")
    tr, te = f.rows(train), f.rows(test)
    assert set(f.episode[tr].tolist()).isdisjoint(f.episode[te].tolist())
    assert tr.numel() + te.numel() == ds.num_steps
    # the rows of an episode are its steps: the features equal the stored proprio of that episode
    e = test[0]
    assert torch.equal(f.x[f.episode == e], ds.episode(ds.episode_ids[e])[keys.STATE].as_subclass(torch.Tensor))


def test_split_errors():
    with pytest.raises(ValueError, match="at least two tasks"):
        episode_folds([0, 0, 0], 2)
    with pytest.raises(ValueError, match=r"tasks \[1\] have a single episode"):
        episode_folds([0, 0, 1], 2)
    with pytest.raises(ValueError, match="num_folds"):
        episode_folds([0, 0, 1, 1], 1)
    with pytest.raises(ValueError, match="fold must be"):
        split_episodes([0, 0, 1, 1], num_folds=2, fold=2)


def test_proprio_history_matches_a_direct_window():
    s = torch.randn(6, 3)
    h = proprio_history(s, 4)
    for t in range(6):
        window = [s[j] if j >= 0 else torch.zeros(3) for j in range(t - 3, t + 1)]
        assert torch.equal(h[t], torch.cat(window))


def test_history_features_restart_at_every_episode(tmp_path):
    ds = make_dataset(tmp_path / "d", num_episodes=3, num_tasks=3, image_keys=(), lengths=[4, 5, 6])
    f = step_features(ds, "proprio_history", history=3)
    first = torch.tensor([0, 4, 9])
    assert f.x.shape == (15, 27) and (f.x[first, :18] == 0).all()  # the two older slots are zero at t = 0


def _fit(ds, feats, *, epochs=30):
    train, test = split_episodes(ds.episode_task_ids, num_folds=3, fold=0, seed=0)
    tr, te = feats.rows(train), feats.rows(test)
    torch.manual_seed(0)
    clf = TaskClassifier(feats.x.shape[1], 3, hidden=(32,), num_cameras=len(feats.image_keys), camera_dim=8)
    losses = train_classifier(clf, feats, tr, feats.task[tr], epochs=epochs, batch_size=32, lr=3e-3, seed=0)
    pred = predict_tasks(clf, feats, te)
    return task_prediction_metrics(pred, feats.task[te], 3), losses


def test_separable_tasks_are_predicted(tmp_path):
    ds = _write(tmp_path / "d", 3, 6, separable=True)
    m, losses = _fit(ds, step_features(ds, "proprio"))
    assert m["accuracy"] > 0.95 and losses[-1] < losses[0]


def test_identical_tasks_are_at_chance(tmp_path):
    ds = _write(tmp_path / "d", 3, 6, separable=False)
    m, losses = _fit(ds, step_features(ds, "proprio"))
    assert m["num_steps"] == 6 * 20 and abs(m["balanced_accuracy"] - 1 / 3) < 0.15


def test_full_input_reads_object_state_and_cameras(tmp_path):
    ds = make_dataset(tmp_path / "d", num_episodes=6, num_tasks=3, image_size=16)
    f = step_features(ds, "full")
    assert f.x.shape == (ds.num_steps, 9 + 10) and f.image_keys == (keys.IMAGE,)
    imgs = f.camera_batch(torch.tensor([0, 2]))
    assert imgs[0].shape == (2, 3, 16, 16) and imgs[0].dtype == torch.uint8
    m, _ = _fit(ds, f, epochs=1)
    assert m["num_steps"] > 0
    assert step_features(ds, "full", camera_keys=()).image_keys == ()


def test_metrics_against_a_hand_count():
    pred = torch.tensor([0, 1, 1, 2, 2, 2, 0])
    true = torch.tensor([0, 1, 2, 2, 2, 2, 2])
    m = task_prediction_metrics(pred, true, 3, ["a", "b", "c"])
    assert m["accuracy"] == pytest.approx(5 / 7)
    assert m["per_task"] == {"a": 1.0, "b": 1.0, "c": pytest.approx(3 / 5)}
    assert m["balanced_accuracy"] == pytest.approx((1 + 1 + 0.6) / 3)
    assert m["chance"] == pytest.approx(5 / 7) and m["uniform_chance"] == pytest.approx(1 / 3)
    assert m["confusion"] == [[1, 0, 0], [0, 1, 0], [1, 1, 3]]


def _skill_model(**kw):
    torch.manual_seed(0)
    return make_skill_model(tiny_skill_config(image_keys=(), object_state_dim=10, **kw))


def test_compressed_features_match_the_posterior_argmax_z(tmp_path):
    ds = make_dataset(tmp_path / "d", num_episodes=5, num_tasks=3, image_keys=(), lengths=[4, 7, 5, 6, 3])
    model = _skill_model()
    c = compressed_features(model, ds, batch_size=2)
    cz = compressed_features(model, ds, with_z=True, batch_size=3)
    assert c.shape == (ds.num_steps, 1) and cz.shape == (ds.num_steps, 3)
    assert torch.allclose(cz[:, :1], c, atol=1e-6)
    # direct computation, one episode at a time, through SkillModel.infer_skills
    from torchrl.modules import set_recurrent_mode

    rows = []
    for e in ds.episode_ids:
        td = ds.episode(e).to_tensordict().unsqueeze(0)
        td.set(keys.MASK, torch.ones(td.shape, dtype=torch.bool))
        with torch.no_grad(), set_recurrent_mode(True):
            model.infer_skills(td)
            rows.append(model.pi_a.net.compress(td[keys.STATE], td[POSTERIOR_PARAM])[0])
    assert torch.allclose(torch.cat(rows), c, atol=1e-5)
    assert not torch.allclose(c, c[0])  # it varies over steps


def test_bad_inputs_raise(tmp_path):
    ds = make_dataset(tmp_path / "d", num_episodes=4, num_tasks=2, image_keys=())
    with pytest.raises(ValueError, match="valid inputs"):
        step_features(ds, "pixels")
    with pytest.raises(ValueError, match="needs a pretrained skill model"):
        step_features(ds, "compressed")
    with pytest.raises(ValueError, match="Markov subpolicy"):
        compressed_features(_skill_model(subpolicy="lstm"), ds)
    big = make_dataset(tmp_path / "e", num_episodes=8, num_tasks=4, image_keys=())
    with pytest.raises(ValueError, match="embeds 3 tasks"):
        compressed_features(_skill_model(), big)
    with pytest.raises(ValueError, match="num_classes"):
        TaskClassifier(3, 1)
    with pytest.raises(ValueError, match="cameras"):
        TaskClassifier(3, 2, hidden=(4,))(torch.zeros(1, 3), [torch.zeros(1, 3, 8, 8)])
