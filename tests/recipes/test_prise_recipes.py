"""pretrain-prise and finetune-prise smoke runs on synthetic demos (finetuning evaluates in robosuite Lift)."""
import json

import pytest
import torch

from torchrl_skills.evaluation.metrics import ResultsTable
from torchrl_skills.modules.prise import CodeTokenizer, demo_code_sequences
from torchrl_skills.recipes import finetune_prise as F
from torchrl_skills.recipes import pretrain_prise as P
from torchrl_skills.testing import write_multitask_demos
from torchrl_skills.utils.training import EvalConfig, open_demos


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("prise")
    write_multitask_demos(root / "demos")
    cfg = P.smoke()
    cfg.data.root, cfg.data.tasks, cfg.log.run_dir = str(root / "demos"), ["Stack", "PickPlaceCan"], str(root / "pre")
    return root, cfg, P.main(cfg)


def test_pretrain_writes_checkpoints_and_tokenizers(pretrained):
    root, cfg, out = pretrained
    run = root / "pre"
    assert out["epochs"] == 2 and out["resumed_from"] == 0 and out["checkpoint"].endswith("ckpt_0002.pt")
    assert sorted(p.name for p in (run / "checkpoints").glob("*.pt")) == ["ckpt_0001.pt", "ckpt_0002.pt"]
    assert sorted(p.name for p in (run / "tokenizers").glob("*.json")) == ["tokenizer_0001.json", "tokenizer_0002.json"]
    assert json.loads((run / "config.json").read_text())["bpe"]["vocab_size"] == 40
    # the final tokenizer is the last checkpoint's, and it encodes that model's demo codes losslessly
    tok = CodeTokenizer.load(out["tokenizer"])
    assert (run / "tokenizer.json").read_text() == (run / "tokenizers" / "tokenizer_0002.json").read_text()
    model, _, tok2 = F.load_prise_model(run, 2)
    seqs = demo_code_sequences(model, open_demos(cfg.data))
    assert len(seqs) == 4 and all(tok.decode(tok.encode(s)) == s for s in seqs)
    assert tok2.vocab_size == tok.vocab_size == out["final"]["vocab_size"]
    assert out["final"]["loss_decoder"] > 0 and "dynamics_cos" in out["final"]


def test_pretrain_resumes(pretrained, tmp_path):
    root, cfg, _ = pretrained
    again = P.main(cfg)  # nothing left to do
    assert again["resumed_from"] == 2 and again["epochs"] == 2
    cfg3 = P.smoke()
    cfg3.data, cfg3.log.run_dir = cfg.data, str(tmp_path / "pre")
    cfg3.optim.epochs = 1
    P.main(cfg3)
    cfg3.optim.epochs = 2
    out = P.main(cfg3)
    assert out["resumed_from"] == 1 and (tmp_path / "pre" / "tokenizers" / "tokenizer_0002.json").is_file()


def test_finetune_evaluates_in_robosuite(pretrained, tmp_path):
    root, _, _ = pretrained
    fc = F.smoke()
    fc.pretrained, fc.pretrained_epoch, fc.log.run_dir = str(root / "pre"), 1, str(tmp_path / "ft")
    fc.data.root, fc.data.tasks = str(root / "demos"), ["Lift"]
    fc.eval = EvalConfig(task="robosuite/Lift", dataset_task="Lift", num_rollouts=1, max_steps=5, cameras=[],
                         object_state_dim=0)
    out = F.main(fc)
    assert out["method"] == "prise" and out["pretrain_epochs"] == 1 and out["pretrained"].endswith("ckpt_0001.pt")
    table = ResultsTable.from_csv(out["results_csv"])
    assert [(r.method, r.task, r.seed, r.epoch, r.num_rollouts, r.pretrain_epochs) for r in table.records] == [
        ("prise", "Lift", 95, 1, 1, 1), ("prise", "Lift", 95, 2, 1, 1)]
    assert out["rollout_codes_per_token"] >= 1.0
    assert out["train"]["loss_token"] > 0 and 0 <= out["train"]["token_accuracy"] <= 1
    assert (tmp_path / "ft" / "success_curve.png").is_file()
    # the finetuned checkpoint holds the token policy and rebuilds from its own config
    payload = torch.load(tmp_path / "ft" / "checkpoints" / "ckpt_0002.pt", weights_only=False)
    assert payload["kind"] == "prise" and payload["model_config"]["vocab_size"] == out["vocab_size"]
    model, _, tok = F.load_prise_model(tmp_path / "ft")
    assert tok is not None and tok.vocab_size == out["vocab_size"] and model.token_policy is not None


def test_eval_of_a_finetuned_prise_checkpoint_equals_the_finetune_jobs_own_evaluation(pretrained, tmp_path):
    """`torchrl-skills eval` on a finetune-prise checkpoint (issue 13: its PRISE path): with the finetuning's own
    eval settings (seed 1000, hashed seeds, 2 rollouts of 10 steps) it replays the same episodes: the same
    successes, lengths and token choices step by step (codes played per chosen token)."""
    from torchrl_skills.recipes import evaluate as E

    root, _, _ = pretrained
    fc = F.smoke()
    fc.pretrained, fc.log.run_dir, fc.optim.epochs = str(root / "pre"), str(tmp_path / "ft"), 1
    fc.data.root, fc.data.tasks = str(root / "demos"), ["Lift"]
    fc.eval = EvalConfig(task="robosuite/Lift", dataset_task="Lift", num_rollouts=2, max_steps=10, cameras=[],
                         object_state_dim=0)
    ft = F.main(fc)
    ev = E.smoke()
    ev.checkpoint, ev.run_dir, ev.tasks, ev.num_rollouts, ev.max_steps = str(tmp_path / "ft"), str(tmp_path / "ev"), \
        ["robosuite/Lift"], 2, 10
    out = E.main(ev)
    task = out["tasks"]["robosuite/Lift"]
    assert out["kind"] == "prise" and out["epoch"] == 1 and (out["seed"], out["seeding"]) == (fc.eval.seed, "hashed")
    assert task["success"] == ft["final_success"] and task["rollout_length"] == [10, 10]
    assert task["rollout_codes_per_token"] == ft["rollout_codes_per_token"] >= 1.0
    assert task["task_id"] == open_demos(fc.data).task_id("Lift")
    assert task["ci_low"] <= task["success"] <= task["ci_high"] and task["num_rollouts"] == 2


def test_finetune_errors(pretrained, tmp_path):
    root, _, _ = pretrained
    with pytest.raises(ValueError, match="data.tasks"):
        F.FinetunePriseConfig(data=F.DataConfig(tasks=[]))
    with pytest.raises(ValueError, match="loss.label"):
        F.TokenLossConfig(label="greedy")
    fc = F.smoke()
    fc.pretrained, fc.log.run_dir = str(tmp_path / "nothing"), str(tmp_path / "ft")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        F.main(fc)
    (tmp_path / "copy" / "checkpoints").mkdir(parents=True)
    (tmp_path / "copy" / "checkpoints" / "ckpt_0001.pt").write_bytes((root / "pre" / "checkpoints" / "ckpt_0001.pt").read_bytes())
    with pytest.raises(FileNotFoundError, match="no PRISE tokenizer"):
        F.load_prise_model(tmp_path / "copy")
    with pytest.raises(ValueError, match="bpe.vocab_size=5 must be >= model.num_codes=10"):
        P.PretrainPriseConfig(bpe=P.BPEConfig(vocab_size=5))


def test_cli_builds_both_jobs():
    from torchrl_skills.recipes.cli import make_config

    assert isinstance(make_config("pretrain-prise", "smoke", ["bpe.vocab_size=30"]), P.PretrainPriseConfig)
    fc = make_config("finetune-prise", "cpu", ["method=prise-lift"])
    assert fc.method == "prise-lift" and fc.pretrained == "runs/prise/pretrain"
    assert set(P.PRESETS) == set(F.PRESETS) == {"smoke", "cpu", "paper"}


@pytest.fixture(scope="module")
def robosuite_demos(tmp_path_factory):
    from torchrl_skills.envs.collect import collect_dataset

    root = tmp_path_factory.mktemp("prise-vq") / "demos"
    collect_dataset(root, ["robosuite/Lift", "robosuite/Stack", "robosuite/PickPlaceCan"], 4, cameras=(), seed=0,
                    horizon=300, progress=False)
    return root


def _vq_run(root, run_dir, **model):
    from torchrl_skills.recipes import pretrain_prise
    from torchrl_skills.utils.training import DataConfig, LogConfig, OptimConfig

    cfg = pretrain_prise.PretrainPriseConfig(
        data=DataConfig(root=str(root), batch_size=4), model=pretrain_prise._cpu_model(3, 23),
        loss=pretrain_prise.PriseLossConfig(decoder_weight=1.0),
        bpe=pretrain_prise.BPEConfig(vocab_size=40, min_frequency=5, max_token_length=20),
        optim=OptimConfig(epochs=40, lr=1e-3, checkpoint_every=40, grad_clip=1.0, num_threads=1, seed=95),
        log=LogConfig(run_dir=str(run_dir), backend="none"))
    for k, v in model.items():
        setattr(cfg.model, k, v)
    return pretrain_prise.main(cfg)["codebook"]


def test_the_ema_codebook_does_not_collapse_where_the_gradient_codebook_does(robosuite_demos, tmp_path):
    """issue 29: on real robosuite demos (the cpu preset's model and optimisation, 12 demos, 40 epochs) PRISE's
    gradient-trained codebook collapses to one code and its VQ loss runs to hundreds of times its best; the EMA
    codebook with dead-code restarts (the default) keeps several codes and its VQ loss within 20x its best."""
    new = _vq_run(robosuite_demos, tmp_path / "ema")
    assert not new["diverged"] and new["codes_used"] >= 3 and new["vq_vs_best"] < 20, new
    old = _vq_run(robosuite_demos, tmp_path / "grad", vq_ema_decay=0.0, vq_restart_dead=0.0)
    assert old["diverged"] and old["codes_used"] <= 2 and old["vq_vs_best"] > 100, old
