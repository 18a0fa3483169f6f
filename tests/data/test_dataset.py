"""DemoDataset: subsets (split / filter / first_n), window sampler boundaries and masks, whole-episode loader."""
import pytest
import torch
from tensordict import MemoryMappedTensor

from torchrl_skills import keys
from torchrl_skills.data import DemoDataset, image_transform
from torchrl_skills.testing import make_dataset, make_episode

LENGTHS = [3, 9, 2, 7, 5, 12, 4, 6]


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "ds"
    return make_dataset(root, len(LENGTHS), num_tasks=2, lengths=LENGTHS,
                        image_keys=(keys.IMAGE, keys.WRIST_IMAGE))


def _check_windows(batch, ds, L):
    B = batch.batch_size[0]
    assert batch.batch_size == (B, L)
    mask = batch[keys.MASK]
    assert mask.shape == (B, L) and mask.dtype == torch.bool
    ep = batch[keys.EPISODE]
    step = batch[keys.STEP].squeeze(-1)
    lengths = dict(zip(ds.episode_ids, ds.episode_lengths))
    for b in range(B):
        valid = mask[b]
        n = int(valid.sum())
        assert n >= 1 and valid[:n].all() and not valid[n:].any()  # padding only at the end
        assert (ep[b, :n] == ep[b, 0]).all(), "a window crossed an episode boundary"
        assert int(ep[b, 0]) in lengths
        assert torch.equal(step[b, :n], step[b, 0] + torch.arange(n)), "steps not consecutive"
        T = lengths[int(ep[b, 0])]
        assert n == min(L, T)
        assert int(step[b, n - 1]) <= T - 1
        # the window's content is the episode's
        ref = ds.episode(int(ep[b, 0]))
        torch.testing.assert_close(batch[keys.IMAGE][b, :n], ref[keys.IMAGE][step[b, 0]: step[b, 0] + n])
        assert batch[keys.IS_INIT][b, 0].item()


def test_window_buffer_shapes_masks_boundaries(ds):
    L = 5
    rb = ds.window_buffer(batch_size=16, slice_len=L, seed=0)
    seen = set()
    for _ in range(20):
        batch = rb.sample()
        _check_windows(batch, ds, L)
        seen |= set(batch[keys.EPISODE][:, 0].tolist())
        assert batch[keys.IMAGE].dtype == torch.uint8 and batch[keys.IMAGE].shape[-3:] == (3, 8, 8)
    assert seen == set(ds.episode_ids)


def test_window_buffer_is_read_only(ds):
    rb = ds.window_buffer(batch_size=2, slice_len=2)
    with pytest.raises(ValueError, match="read-only"):
        rb.extend(make_episode(3))
    assert DemoDataset.open(ds.root).num_steps == sum(LENGTHS)


def test_window_language_and_task_id(ds):
    batch = ds.window_buffer(batch_size=8, slice_len=3, seed=1).sample()
    langs = batch[keys.LANGUAGE]
    for b in range(8):
        tid = int(batch[keys.TASK_ID][b, 0])
        assert langs[b][0] == f"do task {tid}"
        assert (batch[keys.TASK_ID][b] == tid).all()


def test_window_buffer_no_pad_and_subset(ds):
    train, valid = ds.split(valid_fraction=0.25, seed=0)
    rb = train.window_buffer(batch_size=32, slice_len=6, pad=False, seed=0)
    batch = rb.sample()
    assert batch[keys.MASK].all()
    eps = set(batch[keys.EPISODE][:, 0].tolist())
    long_train = {e for e, n in zip(train.episode_ids, train.episode_lengths) if n >= 6}
    assert eps <= long_train and eps
    _check_windows(batch, train, 6)
    with pytest.raises(ValueError, match="no episode has 50 steps"):
        ds.window_buffer(batch_size=2, slice_len=50, pad=False)


def test_window_padding_is_masked(ds):
    short = ds.filter(tasks=["task_0"]).first_n(2)  # episodes 0 (3 steps) and 2 (2 steps)
    assert short.episode_lengths == [3, 2]
    batch = short.window_buffer(batch_size=8, slice_len=5, seed=0).sample()
    _check_windows(batch, short, 5)
    n_valid = batch[keys.MASK].sum(-1)
    assert set(n_valid.tolist()) <= {2, 3} and (n_valid < 5).all()


def test_window_seed_reproducible(ds):
    a = ds.window_buffer(batch_size=8, slice_len=4, seed=3).sample()
    b = ds.window_buffer(batch_size=8, slice_len=4, seed=3).sample()
    assert torch.equal(a["index"], b["index"])


def test_image_transform_in_buffer(ds):
    rb = ds.window_buffer(batch_size=4, slice_len=3, transform=image_transform(size=4), seed=0)
    batch = rb.sample()
    for k in (keys.IMAGE, keys.WRIST_IMAGE):
        x = batch[k]
        assert x.dtype == torch.float32 and x.shape == (4, 3, 3, 4, 4)
        assert 0 <= x.min() and x.max() <= 1
    raw = ds.window_buffer(batch_size=4, slice_len=3, transform=image_transform(), seed=0).sample()
    b, t = 0, 0
    s0 = int(raw[keys.STEP][b, t])
    ref = ds.episode(int(raw[keys.EPISODE][b, t]))[keys.IMAGE][s0].float() / 255
    torch.testing.assert_close(raw[keys.IMAGE][b, t], ref)


def test_episode_loader_pads_and_covers_each_episode_once(ds):
    loader = ds.episode_loader(3, shuffle=True, seed=0)
    assert len(loader) == 3
    seen = []
    for batch in loader:
        B, T = batch.batch_size
        mask = batch[keys.MASK]
        lens = mask.sum(-1)
        assert T == int(lens.max())  # padded to the longest of this batch
        for b in range(B):
            n = int(lens[b])
            assert mask[b, :n].all() and not mask[b, n:].any()
            ep = int(batch[keys.EPISODE][b, 0])
            assert n == dict(zip(ds.episode_ids, ds.episode_lengths))[ep]
            assert batch[keys.IS_INIT][b, 0].item() and not batch[keys.IS_INIT][b, 1:].any()
            torch.testing.assert_close(batch[keys.ACTION][b, :n], ds.episode(ep)[keys.ACTION])
            assert (batch[keys.ACTION][b, n:] == 0).all()
            assert batch[keys.LANGUAGE][b][0] == f"do task {ep % 2}"
            seen.append(ep)
    assert sorted(seen) == ds.episode_ids
    order1 = [int(b[keys.EPISODE][i, 0]) for b in ds.episode_loader(3, seed=0) for i in range(b.batch_size[0])]
    assert order1 == seen  # same seed, same first pass
    second = [int(b[keys.EPISODE][i, 0]) for b in loader for i in range(b.batch_size[0])]
    assert sorted(second) == ds.episode_ids and second != seen  # reshuffled next epoch
    plain = [int(b[keys.EPISODE][i, 0]) for b in ds.episode_loader(3, shuffle=False) for i in range(b.batch_size[0])]
    assert plain == ds.episode_ids
    assert len(ds.episode_loader(3, drop_last=True)) == 2


def test_split_deterministic_disjoint_stratified(ds):
    tr1, va1 = ds.split(valid_fraction=0.25, seed=0)
    tr2, va2 = ds.split(valid_fraction=0.25, seed=0)
    assert tr1.episode_ids == tr2.episode_ids and va1.episode_ids == va2.episode_ids
    assert not set(tr1.episode_ids) & set(va1.episode_ids)
    assert sorted(tr1.episode_ids + va1.episode_ids) == ds.episode_ids
    assert sorted(va1.episode_task_ids) == [0, 1]  # one per task
    splits = {tuple(ds.split(valid_fraction=0.25, seed=s)[1].episode_ids) for s in range(6)}
    assert len(splits) > 1
    tr, va = ds.split(valid_fraction=0.0)
    assert va.num_episodes == 0 and tr.num_episodes == len(LENGTHS)


def test_filter_first_n_episode_td(ds):
    t1 = ds.filter(tasks=["task_1"])
    assert t1.episode_ids == [1, 3, 5, 7] and set(t1.episode_task_ids) == {1}
    assert ds.filter(tasks=[1]).episode_ids == t1.episode_ids
    assert ds.first_n(2).episode_ids == [0, 1, 2, 3]
    assert ds.first_n(3, task="task_1").episode_ids == [1, 3, 5]
    assert ds.first_n(2, task="task_1").episode_ids == ds.first_n(3, task="task_1").episode_ids[:2]
    with pytest.raises(ValueError, match="task 'task_0' has 4 episodes here, fewer than n=5"):
        ds.first_n(5, task="task_0")
    # demos start..stop-1 of each task: the validation demos after first_n's training demos
    assert ds.demo_range(2, 4).episode_ids == [4, 5, 6, 7]
    assert ds.demo_range(1, 3, task="task_1").episode_ids == [3, 5]
    assert set(ds.demo_range(2, 4).episode_ids).isdisjoint(ds.first_n(2).episode_ids)
    with pytest.raises(ValueError, match="0 <= start < stop"):
        ds.demo_range(3, 3)
    with pytest.raises(KeyError, match="no task 'nope'"):
        ds.filter(tasks=["nope"])
    with pytest.raises(KeyError, match="episode 0 is not in this dataset"):
        t1.episode(0)
    assert t1.td.batch_size == (sum(LENGTHS[1::2]),)
    torch.testing.assert_close(t1.td[keys.ACTION][:9], ds.episode(1)[keys.ACTION])
    assert ds.first_n(2).td.batch_size == (sum(LENGTHS[:4]),)
    assert ds.filter(success=False).num_episodes == 0
    assert ds.select([5, 1, 2]).episode_ids == [1, 2, 5]
    assert ds.filter(tasks=["task_1"]).first_n(2).episode_ids == [1, 3]  # first n of each task of the subset
    with pytest.raises(KeyError, match=r"episodes \[0\] are not in this dataset"):
        t1.select([0, 1])


def test_dataset_reopens_read_only_memmap(ds):
    again = DemoDataset.open(ds.root)
    assert isinstance(again.td[keys.IMAGE], MemoryMappedTensor)
    torch.testing.assert_close(again.td[keys.IMAGE], ds.td[keys.IMAGE])
    ref = make_episode(LENGTHS[3], seed=3, image_keys=(keys.IMAGE, keys.WRIST_IMAGE))
    torch.testing.assert_close(again.episode(3)[keys.WRIST_IMAGE], ref[keys.WRIST_IMAGE])


# ---------------------------------------------------------------- reused output buffers (window_buffer default)
def _tensors(td):
    return {k: td.get(k) for k in td.keys(True, True) if isinstance(td.get(k), torch.Tensor)}


def _assert_same(a, b):
    ta, tb = _tensors(a), _tensors(b)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert ta[k].dtype == tb[k].dtype and torch.equal(ta[k], tb[k]), k


def _block_ptr(batch):
    return batch[keys.IMAGE].untyped_storage().data_ptr()


def test_window_buffer_reused_buffers_equal_fresh_path_and_are_reused(ds):
    reused = ds.window_buffer(batch_size=16, slice_len=5, seed=4)
    fresh = ds.window_buffer(batch_size=16, slice_len=5, seed=4, reuse_buffers=False)
    ptrs = set()
    batch = None
    for _ in range(12):
        batch = reused.sample()  # the previous batch is still referenced while the next one is gathered
        ptrs.add(_block_ptr(batch))
        _assert_same(batch, fresh.sample())
        _check_windows(batch, ds, 5)
    # a loop holding one batch cycles through two blocks, and every leaf of a batch lives in its block
    assert len(ptrs) == 2
    assert batch[keys.WRIST_IMAGE].untyped_storage().data_ptr() == _block_ptr(batch)
    assert batch["action"].untyped_storage().data_ptr() == _block_ptr(batch)
    assert fresh._storage.reuse_buffers is False and not fresh._storage._slots


def test_window_buffer_never_overwrites_a_referenced_batch(ds):
    reused = ds.window_buffer(batch_size=16, slice_len=5, seed=7)
    fresh = ds.window_buffer(batch_size=16, slice_len=5, seed=7, reuse_buffers=False)
    kept = [reused.sample() for _ in range(5)]  # more than the pool holds: the rest are allocated fresh
    twins = [fresh.sample() for _ in range(5)]
    # only a view of one leaf survives of the next batch: its block stays busy
    view = reused.sample()[keys.IMAGE][:, 1]
    twins.append(fresh.sample())
    for _ in range(6):  # the dropped batches' blocks get reused, the held ones must not be
        reused.sample()
        fresh.sample()
    for a, b in zip(kept, twins):
        _assert_same(a, b)
    assert torch.equal(view, twins[-1][keys.IMAGE][:, 1])
    assert len(reused._storage._slots) == reused._storage.max_buffers == 2


def test_demo_storage_max_buffers_is_validated(ds):
    from torchrl_skills.data import DemoStorage

    with pytest.raises(ValueError, match="max_buffers must be a positive int"):
        DemoStorage(ds.td, reuse_buffers=True, max_buffers=0)


@pytest.mark.gpu
def test_window_buffer_pinned_blocks_to_cuda_equal_fresh_path(ds):
    reused = ds.window_buffer(batch_size=16, slice_len=5, seed=2, device="cuda")
    fresh = ds.window_buffer(batch_size=16, slice_len=5, seed=2, reuse_buffers=False)
    assert reused._storage.pin_memory
    out = [reused.sample() for _ in range(8)]  # asynchronous copies out of two reused pinned blocks
    for a in out:
        assert a[keys.IMAGE].is_cuda
        _assert_same(a.cpu(), fresh.sample())
