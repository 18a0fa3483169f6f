import random

import numpy as np
import pytest
import torch

from torchrl_skills.utils.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint


def test_roundtrip_restores_model_optimizer_and_rng(tmp_path):
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    net(torch.randn(4, 3)).sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "ckpt_0001.pt", {"net": net}, {"opt": opt}, epoch=1)
    expected = (random.random(), np.random.rand(), torch.rand(1))

    net2 = torch.nn.Linear(3, 2)
    opt2 = torch.optim.Adam(net2.parameters(), lr=1e-2)
    random.random(), np.random.rand(), torch.rand(1)  # move the RNGs on
    payload = load_checkpoint(path, {"net": net2}, {"opt": opt2})
    assert payload["epoch"] == 1
    assert torch.equal(net.weight, net2.weight)
    assert opt2.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]
    assert (random.random(), np.random.rand()) == expected[:2]
    assert torch.equal(torch.rand(1), expected[2])


def test_latest_and_errors(tmp_path):
    net = torch.nn.Linear(1, 1)
    assert latest_checkpoint(tmp_path) is None
    for i in (2, 10, 9):
        save_checkpoint(tmp_path / f"ckpt_{i:04d}.pt", {"net": net})
    assert latest_checkpoint(tmp_path).name == "ckpt_0010.pt"
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(KeyError, match=r"no module 'policy'.*\['net'\]"):
        load_checkpoint(tmp_path / "ckpt_0002.pt", {"policy": net})


def test_read_checkpoint_with_mmap_sees_the_same_payload_and_the_same_errors(tmp_path):
    """eval looks at a checkpoint's kind through mmap (the weights are not read), then loads it once."""
    from torchrl_skills.utils.checkpoint import CorruptCheckpointError, read_checkpoint

    net = torch.nn.Linear(3, 2)
    path = save_checkpoint(tmp_path / "ckpt_0001.pt", {"net": net}, epoch=1, kind="toy")
    mapped, full = read_checkpoint(path, mmap=True), read_checkpoint(path)
    assert mapped["kind"] == full["kind"] == "toy" and mapped["epoch"] == 1
    assert torch.equal(mapped["modules"]["net"]["weight"], full["modules"]["net"]["weight"])
    path.write_bytes(path.read_bytes()[:100])
    for mmap in (True, False):
        # mmap reads do not check the digest (they read little), full reads do: both refuse the file
        with pytest.raises(CorruptCheckpointError, match="corrupt checkpoint, (cannot be read|its sha256)"):
            read_checkpoint(path, mmap=mmap)
