"""Paper A's LIBERO-90 split and the libero presets: no LIBERO needed (runs in every venv)."""
from torchrl_skills.envs import list_tasks
from torchrl_skills.envs.libero import PAPER_A_LIBERO_HELDOUT, libero_task_names, paper_a_libero_split
from torchrl_skills.recipes.cli import make_config

#: Appendix B, Table 2 of Paper A, as printed ("<SCENE> <language>")
APPENDIX_B = [
    "STUDY SCENE2 pick up the book and place it in the right compartment of the caddy",
    "STUDY SCENE3 pick up the book and place it in the front compartment of the caddy",
    "STUDY SCENE3 pick up the book and place it in the left compartment of the caddy",
    "STUDY SCENE3 pick up the book and place it in the right compartment of the caddy",
    "STUDY SCENE3 pick up the red mug and place it to the right of the caddy",
    "STUDY SCENE3 pick up the white mug and place it to the right of the caddy",
    "STUDY SCENE4 pick up the book in the middle and place it on the cabinet shelf",
    "STUDY SCENE4 pick up the book on the left and place it on top of the shelf",
    "STUDY SCENE4 pick up the book on the right and place it on the cabinet shelf",
    "STUDY SCENE4 pick up the book on the right and place it under the cabinet shelf",
]


def test_heldout_tasks_are_appendix_b_and_libero_90_tasks_80_to_89():
    names = libero_task_names("libero_90")
    assert [n.replace("_", " ") for n in PAPER_A_LIBERO_HELDOUT] == APPENDIX_B
    assert list(PAPER_A_LIBERO_HELDOUT) == names[80:90]  # the reference code finetunes on tasks 80-89
    specs = {s.env_name: s for s in list_tasks(suite="libero", split="libero_90")}
    for name, printed in zip(PAPER_A_LIBERO_HELDOUT, APPENDIX_B):
        assert printed.endswith(specs[name].language_instruction)
    train, heldout = paper_a_libero_split()
    assert heldout == list(PAPER_A_LIBERO_HELDOUT) and train == names[:80]
    assert len(set(train)) == 80 and not set(train) & set(heldout)


def test_libero90_presets_hold_paper_a_split_and_sizes():
    train, heldout = paper_a_libero_split()
    for job in ("pretrain-skills", "train-bc"):
        cfg = make_config(job, "libero90")
        assert cfg.data.tasks == train and cfg.data.num_demos == 45  # demos 0-44 train, 45-49 validate
        assert cfg.data.batch_size == 3 and cfg.optim.lr == 3e-4 and cfg.optim.epochs == 20
        assert cfg.optim.checkpoint_every == 5 and cfg.optim.device == "cuda"
        assert cfg.model.image_keys == (("observation", "image"), ("observation", "wrist_image"))
        assert cfg.model.camera == "resnet18" and cfg.model.num_tasks == 90 and cfg.model.state_dim == 9
        smoke = make_config(job, "libero-smoke")
        assert smoke.optim.device == "cpu" and smoke.model.image_keys == cfg.model.image_keys
        assert smoke.model.camera == "conv" and smoke.data.root == "runs/libero-smoke/demos"
    skills = make_config("pretrain-skills", "libero90").model
    assert (skills.num_skills, skills.param_dim, skills.q_hidden, skills.prior_hidden) == (10, 2, 1024, 1024)
    assert make_config("train-bc", "libero90").model.lstm_hidden == 1024
    ev = make_config("eval", "libero90")
    assert ev.tasks == [f"libero/libero_90/{t}" for t in heldout] and ev.protocol == "libero"
    assert make_config("eval", "libero-smoke").checkpoint == make_config("pretrain-skills", "libero-smoke").log.run_dir
