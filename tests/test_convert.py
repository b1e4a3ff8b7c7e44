"""lerobot-sodp-convert: sources -> LeRobotDataset, exact values, --select, bad inputs, no clobbering."""

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from replay_data import write_flat, write_mtdiff

from lerobot_sodp.data.sources.select import parse_selection, select_episodes
from lerobot_sodp.scripts import convert as convert_script

CLI = str(Path(sys.executable).with_name("lerobot-sodp-convert"))


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([CLI, *args], capture_output=True, text=True, timeout=120)


def run_main(monkeypatch, *args: str) -> None:
    """The CLI's own entry point in-process: same draccus parsing and error handling, no interpreter start."""
    monkeypatch.setattr(sys, "argv", ["lerobot-sodp-convert", "--progress=false", *args])
    convert_script.main()


def episodes_of(ds: LeRobotDataset) -> list[dict]:
    """Per episode: task and stacked frames, read back through LeRobotDataset's own indexing."""
    out = []
    for ep in range(ds.num_episodes):
        a, b = ds.meta.episodes[ep]["dataset_from_index"], ds.meta.episodes[ep]["dataset_to_index"]
        items = [ds[i] for i in range(a, b)]
        keys = [k for k in items[0] if k != "task"]
        frames = {k: np.stack([it[k].numpy() for it in items]) for k in keys}
        out.append({"task": items[0]["task"], **frames})
    return out


def assert_episode_equal(got: dict, src: dict, done_key: str = "terminals") -> None:
    np.testing.assert_array_equal(got["observation.state"], src["observations"].astype(np.float32))
    np.testing.assert_array_equal(got["action"], src["actions"].astype(np.float32))
    np.testing.assert_array_equal(got["next.reward"], src["rewards"].astype(np.float32))
    np.testing.assert_array_equal(got["next.done"], src[done_key].astype(bool))
    if "success" in src:
        np.testing.assert_array_equal(got["next.success"], src["success"].astype(bool))
    np.testing.assert_array_equal(got["frame_index"], np.arange(len(src["actions"])))


def test_mtdiff_folder_roundtrip_through_cli(tmp_path):
    # 12 episodes: numeric order of <i>.npz (0, 1, 2, ..., 10, 11) differs from the lexicographic one
    reach = [12, 30, 9, 15, 5, 6, 7, 8, 9, 10, 21, 13]
    src = write_mtdiff(tmp_path / "mtd", {"reach-v2": reach, "push-v2": [40, 11]})
    root = tmp_path / "ds"
    res = run_cli("--format=mtdiff", f"--input={tmp_path / 'mtd'}", "--repo_id=local/mtd", f"--root={root}")
    assert res.returncode == 0, res.stderr
    ds = LeRobotDataset("local/mtd", root=root)
    assert ds.fps == 80
    assert ds.features["observation.state"]["shape"] == (39,) and ds.features["action"]["shape"] == (4,)
    assert set(ds.meta.tasks.index) == {"reach-v2", "push-v2"}
    expected = [("push-v2", e) for e in src["push-v2"]] + [("reach-v2", e) for e in src["reach-v2"]]
    got = episodes_of(ds)
    assert [g["task"] for g in got] == [t for t, _ in expected]
    assert [len(g["action"]) for g in got] == [len(e["actions"]) for _, e in expected]
    for g, (_, e) in zip(got, expected):
        assert_episode_equal(g, e)
    prov = (root / "meta/provenance.json").read_text()
    assert '"format": "mtdiff"' in prov and '"selection": "all"' in prov


def test_flat_buffer_roundtrip_and_select(tmp_path, monkeypatch):
    lengths = [50, 30, 20, 40, 60]
    arrays = write_flat(tmp_path / "bufs/reach-v3.npz", lengths)
    write_flat(tmp_path / "bufs/drawer-close-v3.npz", [25, 25], seed=3)
    root = tmp_path / "ds"
    run_main(
        monkeypatch,
        "--format=flat",
        f"--input={tmp_path / 'bufs'}",
        "--tasks=reach-v3",
        "--select=first:0.5",
        "--repo_id=local/flat",
        f"--root={root}",
    )
    ds = LeRobotDataset("local/flat", root=root)
    # budget floor(0.5 * 200) = 100: 50 + 30 + 20 fit, the 40-step episode would exceed it
    assert [ds.meta.episodes[i]["length"] for i in range(ds.num_episodes)] == [50, 30, 20]
    assert list(ds.meta.tasks.index) == ["reach-v3"]
    ends = np.cumsum(lengths)
    for i, g in enumerate(episodes_of(ds)):
        a, b = ends[i] - lengths[i], ends[i]
        assert_episode_equal(g, {k: v[a:b] for k, v in arrays.items()}, done_key="dones")

    root2 = tmp_path / "ds_last"
    run_main(
        monkeypatch,
        "--format=flat",
        f"--input={tmp_path / 'bufs/reach-v3.npz'}",
        "--select=last:0.3",
        "--repo_id=local/flat",
        f"--root={root2}",
    )
    ds2 = LeRobotDataset("local/flat", root=root2)
    assert [ds2.meta.episodes[i]["length"] for i in range(ds2.num_episodes)] == [60]  # 60 <= 60, +40 > 60
    np.testing.assert_array_equal(ds2[0]["observation.state"].numpy(), arrays["observations"][140])


def test_split_state_writes_the_hand_and_the_environment_as_a_diffusion_policy_reads_them(
    tmp_path, monkeypatch
):
    lengths = [30, 20]
    arrays = write_flat(tmp_path / "reach-v3.npz", lengths)
    root = tmp_path / "ds"
    run_main(
        monkeypatch,
        "--format=flat",
        f"--input={tmp_path / 'reach-v3.npz'}",
        "--split_state=true",
        "--repo_id=local/split",
        f"--root={root}",
    )
    ds = LeRobotDataset("local/split", root=root)
    assert ds.meta.features["observation.state"]["shape"] == (4,)
    assert ds.meta.features["observation.environment_state"]["shape"] == (35,)
    ends = np.cumsum(lengths)
    for i, got in enumerate(episodes_of(ds)):
        obs = arrays["observations"][ends[i] - lengths[i] : ends[i]]
        np.testing.assert_array_equal(got["observation.state"], obs[:, :4])
        np.testing.assert_array_equal(got["observation.environment_state"], obs[:, 4:])
        np.testing.assert_array_equal(got["action"], arrays["actions"][ends[i] - lengths[i] : ends[i]])

    # the widths the split is defined for, or an error naming the input and the shape; nothing written
    np.savez(tmp_path / "narrow.npz", **{**arrays, "observations": arrays["observations"][:, :10]})
    with pytest.raises(SystemExit) as exc:
        run_main(
            monkeypatch,
            "--format=flat",
            f"--input={tmp_path / 'narrow.npz'}",
            "--split_state=true",
            f"--root={tmp_path / 'narrow_ds'}",
        )
    assert "narrow.npz" in str(exc.value.code) and "(39,)" in str(exc.value.code)
    assert not (tmp_path / "narrow_ds").exists()


def test_flat_trailing_partial_episode_is_kept(tmp_path, monkeypatch):
    arrays = write_flat(tmp_path / "reach-v3.npz", [10, 10, 7])
    arrays["dones"][-1] = 0  # the buffer was saved mid-episode
    np.savez(tmp_path / "reach-v3.npz", **arrays)
    run_main(
        monkeypatch, "--format=flat", f"--input={tmp_path / 'reach-v3.npz'}", f"--root={tmp_path / 'ds'}"
    )
    ds = LeRobotDataset("x", root=tmp_path / "ds")
    assert [ds.meta.episodes[i]["length"] for i in range(3)] == [10, 10, 7]


@pytest.mark.parametrize(
    ("lengths", "spec", "expected"),
    [
        ([10, 10, 10, 10], "first:0.5", [0, 1]),
        ([10, 10, 10, 10], "last:0.5", [2, 3]),
        ([10, 10, 10, 10], "first:0.49", [0]),  # floor(19.6)=19: one episode of 10
        ([30, 5, 5], "first:0.1", [0]),  # the first episode alone exceeds the budget: still kept
        ([5, 5, 30], "last:0.1", [2]),
        ([3, 3, 3], "first:1", [0, 1, 2]),
        ([7, 9], "all", [0, 1]),
        ([10] * 100, "first:0.29", list(range(29))),  # no float rounding surprise at 0.29 * 1000
    ],
)
def test_select_episodes(lengths, spec, expected):
    assert select_episodes(lengths, spec) == expected


@pytest.mark.parametrize("spec", ["first", "first:0", "last:1.5", "middle:0.5", "first:x"])
def test_bad_select_is_refused(spec):
    with pytest.raises(ValueError, match="--select"):
        parse_selection(spec)


def _bad_mtdiff(tmp: Path, kind: str) -> tuple[list[str], str]:
    src = write_mtdiff(tmp / "in", {"reach-v2": [10, 10, 10]})
    target = tmp / "in/reach-v2/1.npz"
    ep = dict(src["reach-v2"][1])
    if kind == "truncated":
        target.write_bytes(target.read_bytes()[:200])
        return [], f"{target}: unreadable or truncated"
    if kind == "garbage":
        target.write_bytes(b"not a zip file at all")
        return [], f"{target}: unreadable or truncated"
    if kind == "missing_key":
        del ep["rewards"]
        msg = f"{target}: missing key 'rewards'"
    elif kind == "missing_done":
        del ep["terminals"]
        msg = f"{target}: missing key 'terminals' or 'dones'"
    elif kind == "nan":
        ep["observations"][3, 5] = np.nan
        msg = f"{target}: key 'observations' has a non-finite value nan at index (3, 5)"
    elif kind == "inf":
        ep["rewards"][4] = np.inf
        msg = f"{target}: key 'rewards' has a non-finite value inf at index (4,)"
    elif kind == "wrong_dims":
        ep["actions"] = ep["actions"][:, :3]
        msg = f"{target}: key 'actions' expected shape (T, 4), got (10, 3)"
    elif kind == "obs_1d":
        ep["observations"] = ep["observations"][:, 0]
        msg = f"{target}: key 'observations' expected shape (T, 39), got (10,)"
    elif kind == "unequal":
        ep["rewards"] = ep["rewards"][:9]
        msg = f"{target}: arrays of unequal length"
    elif kind == "bad_flag":
        ep["terminals"][2] = 0.5
        msg = f"{target}: key 'terminals' expected 0/1 flags, got 0.5 at index 2"
    np.savez_compressed(target, **ep)
    return [], msg


def _bad_flat(tmp: Path, kind: str) -> tuple[list[str], str]:
    path = tmp / "in/reach-v3.npz"
    arrays = write_flat(path, [10, 10])
    if kind == "flat_nan":
        arrays["actions"][7, 1] = np.nan
        msg = f"{path}: key 'actions' has a non-finite value nan at index (7, 1)"
    elif kind == "flat_unequal":
        arrays["dones"] = arrays["dones"][:15]
        msg = f"{path}: arrays of unequal length"
    elif kind == "flat_missing":
        del arrays["dones"]
        msg = f"{path}: missing key 'dones'"
    elif kind == "flat_wrong_obs":
        arrays["observations"] = arrays["observations"][:, :20]
        msg = f"{path}: key 'observations' expected shape (N, 39), got (20, 20)"
        np.savez(path, **arrays)
        return ["--obs_dim=39"], msg
    np.savez(path, **arrays)
    return [], msg


BAD_MTDIFF = [
    "truncated",
    "garbage",
    "missing_key",
    "missing_done",
    "nan",
    "inf",
    "wrong_dims",
    "obs_1d",
    "unequal",
    "bad_flag",
]
BAD_FLAT = ["flat_nan", "flat_unequal", "flat_missing", "flat_wrong_obs"]


@pytest.mark.parametrize("kind", BAD_MTDIFF + BAD_FLAT)
def test_bad_input_exits_with_file_and_key_and_leaves_nothing(tmp_path, monkeypatch, capsys, kind):
    fmt = "mtdiff" if kind in BAD_MTDIFF else "flat"
    extra, msg = (_bad_mtdiff if fmt == "mtdiff" else _bad_flat)(tmp_path, kind)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(SystemExit) as exc:
        run_main(
            monkeypatch,
            f"--format={fmt}",
            f"--input={tmp_path / 'in'}",
            f"--root={out / 'ds'}",
            "--action_dim=4",
            *extra,
        )
    assert exc.value.code not in (0, None)
    assert msg in str(exc.value.code)
    assert list(out.iterdir()) == []  # neither the dataset nor a temporary folder is left


def test_sb3_pickle_needs_trust_then_converts(tmp_path, monkeypatch):
    from gymnasium import spaces
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.save_util import save_to_pkl

    rng = np.random.default_rng(0)
    buf = ReplayBuffer(25, spaces.Box(-10, 10, (39,), np.float32), spaces.Box(-1, 1, (4,), np.float32), "cpu")
    rows = []
    for t in range(33):  # wraps around: the oldest 8 transitions are overwritten
        obs, act = rng.normal(size=(1, 39)).astype(np.float32), rng.uniform(-1, 1, (1, 4)).astype(np.float32)
        rew, done = np.array([rng.normal()], np.float32), np.array([t % 11 == 10], np.float32)
        buf.add(obs, obs, act, rew, done, [{}])
        rows.append((obs[0], act[0], rew[0], done[0]))
    save_to_pkl(tmp_path / "buf.pkl", buf)
    root = tmp_path / "ds"
    with pytest.raises(SystemExit) as exc:
        run_main(monkeypatch, "--format=sb3", f"--input={tmp_path / 'buf.pkl'}", f"--root={root}")
    assert "--trust_pickle=true" in str(exc.value.code) and not root.exists()

    run_main(
        monkeypatch,
        "--format=sb3",
        f"--input={tmp_path / 'buf.pkl'}",
        "--trust_pickle=true",
        "--task=reach-v3",
        f"--root={root}",
    )
    ds = LeRobotDataset("x", root=root)
    kept = rows[8:]  # insertion order, oldest surviving first; episodes end at t=10, 21, 32
    assert [ds.meta.episodes[i]["length"] for i in range(ds.num_episodes)] == [3, 11, 11]
    assert list(ds.meta.tasks.index) == ["reach-v3"]
    got = np.stack([ds[i]["observation.state"].numpy() for i in range(len(ds))])
    np.testing.assert_array_equal(got, np.stack([r[0] for r in kept]))
    np.testing.assert_array_equal(
        np.stack([ds[i]["action"].numpy() for i in range(len(ds))]), np.stack([r[1] for r in kept])
    )


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_existing_root_is_never_touched_without_overwrite(tmp_path, monkeypatch):
    write_flat(tmp_path / "a/reach-v3.npz", [10, 10])
    write_flat(tmp_path / "b/push-v3.npz", [12, 12], seed=1)
    root = tmp_path / "ds"
    run_main(monkeypatch, "--format=flat", f"--input={tmp_path / 'a'}", f"--root={root}")
    before = _tree_digest(root)
    res = run_cli("--format=flat", f"--input={tmp_path / 'b'}", f"--root={root}")
    assert res.returncode != 0 and "already exists" in res.stderr and "--overwrite=true" in res.stderr
    assert _tree_digest(root) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "ds"]
    run_main(monkeypatch, "--format=flat", f"--input={tmp_path / 'b'}", f"--root={root}", "--overwrite=true")
    assert list(LeRobotDataset("x", root=root).meta.tasks.index) == ["push-v3"]


def test_help_documents_every_field():
    import dataclasses

    res = run_cli("--help")
    assert res.returncode == 0
    for field in dataclasses.fields(convert_script.ConvertConfig):
        assert f"--{field.name} " in res.stdout, field.name
    assert "first:F" in res.stdout and "trust" in res.stdout


def test_mtdiff_enforces_metaworld_widths_unless_overridden(tmp_path, monkeypatch):
    """Every episode 5-d: the width is not taken from the first episode, MTDiff's 4-d default holds."""
    src = write_mtdiff(tmp_path / "in", {"reach-v2": [10, 10]})
    for i, ep in enumerate(src["reach-v2"]):
        wide = {**ep, "actions": np.concatenate([ep["actions"], ep["actions"][:, :1]], axis=1)}
        np.savez_compressed(tmp_path / "in" / "reach-v2" / f"{i}.npz", **wide)
    args = ("--format=mtdiff", f"--input={tmp_path / 'in'}", "--repo_id=local/w")
    with pytest.raises(SystemExit) as exc:
        run_main(monkeypatch, *args, f"--root={tmp_path / 'a'}")
    msg = str(exc.value.code)
    assert f"{tmp_path / 'in/reach-v2/0.npz'}: key 'actions' expected shape (T, 4), got (10, 5)" in msg
    assert "--obs_dim / --action_dim set others" in msg
    assert not (tmp_path / "a").exists()
    run_main(monkeypatch, *args, f"--root={tmp_path / 'b'}", "--action_dim=5")
    assert LeRobotDataset("local/w", root=tmp_path / "b").meta.features["action"]["shape"] == (5,)
