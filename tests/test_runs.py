"""Tests for eve_gym.runs: manifest, crash-safe appends, resume, sharding, merging."""

from __future__ import annotations

import gzip
import json
import logging
import math
import os
import subprocess

import numpy as np
import pytest

import eve_gym
from eve_gym.runs import (
    EPISODES_GZ_NAME,
    EPISODES_NAME,
    LATENCY_FIELDS,
    LOCK_NAME,
    MANIFEST_NAME,
    RECORD_FIELDS,
    RunDirectory,
    build_manifest,
    compress_records,
    episodes_files,
    gzip_bytes,
    make_record,
    merge_runs,
    read_records,
    record_key,
    shard_episodes,
    validate_record,
)

TASKS = ("PickCube-v1", "OpenDrawer-v1")
ARMS = ("base", "eve")


def synthetic_records(num_episodes: int = 6) -> list[dict]:
    """Two tasks x two arms, deterministic outcomes, NaN STAC for episodes that never replanned."""
    records = []
    for task in TASKS:
        for arm in ARMS:
            for i in range(num_episodes):
                ok = (i + len(arm) + len(task)) % 3 != 0
                records.append(
                    make_record(
                        arm=arm,
                        task=task,
                        episode_id=i,
                        seed=100 + i,
                        success_once=ok,
                        success_at_end=ok and i % 2 == 0,
                        length=50 + i,
                        failure_label="straightforward_success" if ok else "drop_failure",
                        events=["grasped", "dropped"] if not ok else ["grasped", "success"],
                        triggers=i,
                        stac_max=float("nan") if i == 0 else 0.1 * i,
                        stac_cum=0.5 * i,
                        latency={"total_s": 1.0 + i},
                        wall_s=1.5 + i,
                    )
                )
    return records


def new_run(path, manifest=None) -> RunDirectory:
    run = RunDirectory(path)
    run.write_manifest(manifest or {"seeds": list(range(6))})
    return run


def test_record_schema_fields_and_defaults():
    r = make_record(arm="base", task="T", episode_id=0, seed=3)
    assert tuple(k for k in r if k != "extra") == RECORD_FIELDS
    assert set(r["latency"]) == set(LATENCY_FIELDS)
    assert r["error"] is None and math.isnan(r["stac_max"])
    assert record_key(r) == ("base", "T", 0)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("episode_id", 1.5, "`episode_id` must be an int"),
        ("success_once", 1, "`success_once` must be a bool"),
        ("stac_max", "high", "`stac_max` must be a float"),
        ("error", 3, "`error` must be a str or None"),
        ("latency", {"total_s": 1.0, "sample_s": 0.0}, "`latency` must be a dict with keys"),
    ],
)
def test_validate_record_rejects_bad_fields(field, value, match):
    r = make_record(arm="base", task="T", episode_id=0, seed=0)
    r[field] = value
    with pytest.raises(ValueError, match=match):
        validate_record(r)


def test_make_record_rejects_unknown_field():
    with pytest.raises(ValueError, match="unknown record fields"):
        make_record(arm="base", task="T", episode_id=0, seed=0, sucess_once=True)


def test_append_requires_manifest_first(tmp_path):
    run = RunDirectory(tmp_path / "run")
    with pytest.raises(RuntimeError, match="write_manifest"):
        run.append(make_record(arm="base", task="T", episode_id=0, seed=0))
    assert not run.episodes_path.exists()


def test_append_then_read_round_trips_nan_and_numpy(tmp_path):
    run = new_run(tmp_path)
    r = make_record(
        arm="base",
        task="T",
        episode_id=np.int64(2),
        seed=np.int64(7),
        success_once=np.bool_(True),
        stac_cum=np.float32(0.25),
        extra={"video": tmp_path / "v.mp4"},
    )
    run.append(r)
    (back,) = run.read_records()
    assert back["episode_id"] == 2 and back["success_once"] is True and back["stac_cum"] == 0.25
    assert math.isnan(back["stac_max"])
    assert back["extra"] == {"video": str(tmp_path / "v.mp4")}
    text = run.episodes_path.read_text()
    assert text.count("\n") == 1 and "NaN" not in text and '"stac_max": null' in text  # strict JSON

    def no_constants(name):
        raise ValueError(f"non-standard JSON constant {name}")

    json.loads(text, parse_constant=no_constants)


def test_append_is_one_line_each_and_fsynced(tmp_path, monkeypatch):
    run = new_run(tmp_path)
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    for r in synthetic_records(3)[:3]:
        run.append(r)
    assert len(synced) == 3
    assert len(run.episodes_path.read_text().splitlines()) == 3


def test_done_keys_for_resume(tmp_path):
    run = new_run(tmp_path)
    records = synthetic_records(3)
    for r in records[:4]:
        run.append(r)
    crashed = make_record(arm="eve", task="T", episode_id=9, seed=9, error="RuntimeError: boom")
    run.append(crashed)
    # A fresh handle (a resumed process) sees the same keys; a crashed episode counts as done.
    keys = RunDirectory(tmp_path).done_keys()
    assert keys == {record_key(r) for r in records[:4]} | {("eve", "T", 9)}
    todo = [r for r in records if record_key(r) not in keys]
    assert todo == records[4:]


def test_read_records_skips_truncated_last_line(tmp_path, caplog):
    run = new_run(tmp_path)
    records = synthetic_records(2)[:3]
    for r in records:
        run.append(r)
    with open(run.episodes_path, "a") as f:
        f.write(json.dumps(records[0])[:40])  # a crash mid-write
    with caplog.at_level(logging.WARNING, logger="eve_gym.runs"):
        back = run.read_records()
    assert [record_key(r) for r in back] == [record_key(r) for r in records]
    assert "half-written last line" in caplog.text


def test_append_after_crash_drops_partial_line(tmp_path):
    run = new_run(tmp_path)
    records = synthetic_records(2)
    run.append(records[0])
    with open(run.episodes_path, "a") as f:
        f.write('{"arm": "base", "ta')
    resumed = RunDirectory(tmp_path)
    resumed.append(records[1])
    lines = run.episodes_path.read_text().splitlines()
    assert len(lines) == 2
    assert [record_key(r) for r in resumed.read_records()] == [record_key(records[0]), record_key(records[1])]


def test_read_records_rejects_corrupt_middle_line(tmp_path):
    run = new_run(tmp_path)
    run.append(synthetic_records(1)[0])
    with open(run.episodes_path, "a") as f:
        f.write("not json\n")
    run.append(synthetic_records(1)[1])
    with pytest.raises(ValueError, match="line 2 is not valid JSON"):
        run.read_records()


def test_read_records_missing_file_is_empty(tmp_path):
    assert RunDirectory(tmp_path).read_records() == []
    assert RunDirectory(tmp_path).done_keys() == set()


def test_manifest_written_first_with_provenance(tmp_path):
    config = {"num_episodes": 2, "seed": 0, "out": tmp_path, "scale": np.float32(0.5)}
    manifest = build_manifest(config, argv=["eve-eval", "--seed", "0", "--run-name", "a b"], seeds=[0, 1])
    run = RunDirectory(tmp_path / "run")
    run.write_manifest(manifest)
    run.append(make_record(arm="base", task="T", episode_id=0, seed=0))
    assert run.manifest_path.stat().st_mtime_ns <= run.episodes_path.stat().st_mtime_ns
    on_disk = json.loads(run.manifest_path.read_text())
    assert on_disk == manifest
    assert on_disk["config"] == {"num_episodes": 2, "seed": 0, "out": str(tmp_path), "scale": 0.5}
    assert on_disk["eve_gym_version"] == eve_gym.__version__
    assert on_disk["command"] == "eve-eval --seed 0 --run-name 'a b'"
    assert on_disk["seeds"] == [0, 1]
    assert set(on_disk["libraries"]) == {"torch", "numpy", "gymnasium", "mani_skill", "sapien", "diffusers"}
    assert on_disk["libraries"]["numpy"] == np.__version__
    for key in ("python", "hostname", "start_time", "git_commit", "git_dirty"):
        assert key in on_disk
    assert on_disk["start_time"].endswith("+00:00")
    # The package here is a git checkout: the manifest must name its commit.
    repo = os.path.dirname(os.path.dirname(eve_gym.__file__))
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        head = ""
    if head:
        assert on_disk["git_commit"] == head and isinstance(on_disk["git_dirty"], bool)
    else:
        assert on_disk["git_commit"] == "unknown"


def test_manifest_git_unknown_outside_a_repo(monkeypatch):
    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(subprocess, "run", no_git)
    m = build_manifest({}, argv=[], seeds=[])
    assert m["git_commit"] == "unknown" and m["git_dirty"] is None


def test_manifest_missing_library_is_null(monkeypatch):
    from eve_gym import runs as records_mod

    monkeypatch.setattr(records_mod, "_LIBRARIES", ("numpy", "no_such_library_xyz"))
    assert build_manifest({}, argv=[], seeds=[])["libraries"]["no_such_library_xyz"] is None


def test_write_manifest_is_atomic_and_leaves_no_temp(tmp_path):
    run = RunDirectory(tmp_path)
    run.write_manifest({"a": 1})
    run.write_manifest({"a": 2, "nan": float("nan")})
    assert sorted(os.listdir(tmp_path)) == [MANIFEST_NAME]
    assert run.read_manifest()["nan"] is None and run.read_manifest()["a"] == 2  # strict JSON: NaN -> null


def test_write_summary_round_trips(tmp_path):
    run = RunDirectory(tmp_path)
    run.write_summary({"auroc": float("nan"), "k": 3})
    back = json.loads(run.summary_path.read_text())
    assert back["k"] == 3 and back["auroc"] is None  # strict JSON: NaN -> null


@pytest.mark.parametrize("num_shards", [1, 2, 3, 7])
def test_shard_episodes_partition(num_shards):
    shards = [shard_episodes(10, s, num_shards) for s in range(num_shards)]
    assert sorted(i for shard in shards for i in shard) == list(range(10))
    for s, shard in enumerate(shards):
        assert all(i % num_shards == s for i in shard)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((-1, 0, 1), "`num_episodes` must be >= 0"),
        ((5, 0, 0), "`num_shards` must be >= 1"),
        ((5, 2, 2), r"`shard_id` must be in \[0, 2\)"),
        ((5, -1, 2), "`shard_id`"),
        ((5.0, 0, 1), "`num_episodes` must be an int"),
        ((5, True, 2), "`shard_id` must be an int"),
    ],
)
def test_shard_episodes_rejects_bad_args(args, match):
    with pytest.raises(ValueError, match=match):
        shard_episodes(*args)


def _write_run(path, records):
    run = new_run(path, {"run": str(path)})
    for r in records:
        run.append(r)
    return run


def _write_shards(tmp_path, records, num_episodes, num_shards):
    """``records`` of ``num_episodes`` episodes split over ``num_shards`` run folders, as ``--shard`` writes them."""
    shards = []
    for s in range(num_shards):
        ids = set(shard_episodes(num_episodes, s, num_shards))
        shards.append(_write_run(tmp_path / f"shard{s}", [r for r in records if r["episode_id"] in ids]))
    return shards


def test_merge_of_shards_equals_unsharded(tmp_path):
    records = synthetic_records(7)
    shards = _write_shards(tmp_path, records, 7, 3)
    stats = merge_runs([sh.out_dir for sh in shards], tmp_path / "merged")
    assert stats == {"records": len(records), "duplicates": 0, "conflicts": 0}
    merged = RunDirectory(tmp_path / "merged").read_records()
    expected = sorted(records, key=lambda r: (r["task"], r["arm"], r["episode_id"]))
    assert json.dumps(merged, allow_nan=True) == json.dumps(expected, allow_nan=True)
    manifest = RunDirectory(tmp_path / "merged").read_manifest()
    # relative to the merged folder: no absolute path of this machine in the outputs
    assert [src["path"] for src in manifest["merged_from"]] == [f"../shard{s}" for s in range(3)]
    assert manifest["merged_from"][0]["manifest"] == {"run": str(tmp_path / "shard0")}
    assert manifest["merge_stats"] == stats


def test_merge_deduplicates_and_counts_conflicts(tmp_path):
    records = synthetic_records(4)
    a = _write_run(tmp_path / "a", records)
    # b repeats everything: two exact duplicates with other timings, one that disagrees on outcome.
    rerun = [dict(r) for r in records[:3]]
    rerun[0]["wall_s"] = 99.0
    rerun[1]["latency"] = {**rerun[1]["latency"], "total_s": 42.0}
    rerun[2]["success_once"] = not rerun[2]["success_once"]
    extra = make_record(arm="eve", task="Other-v1", episode_id=0, seed=0)
    b = _write_run(tmp_path / "b", [*rerun, extra])
    stats = merge_runs([a.out_dir, b.out_dir], tmp_path / "merged")
    assert stats == {"records": len(records) + 1, "duplicates": 3, "conflicts": 1}
    merged = {record_key(r): r for r in RunDirectory(tmp_path / "merged").read_records()}
    assert merged[record_key(records[2])]["success_once"] == records[2]["success_once"]  # the first kept
    assert merged[record_key(records[0])]["wall_s"] == records[0]["wall_s"]
    assert ("eve", "Other-v1", 0) in merged
    names = sorted(os.listdir(tmp_path / "merged"))
    assert names == sorted([MANIFEST_NAME, EPISODES_NAME, LOCK_NAME])  # no temp file left
    assert (tmp_path / "merged" / LOCK_NAME).read_text() == ""  # the writer's lock, released


def test_merge_requires_inputs(tmp_path):
    with pytest.raises(ValueError, match="`in_dirs`"):
        merge_runs([], tmp_path)


# ------------------------------------------------------------------ compressed records (episodes.jsonl.gz)
def test_compress_records_keeps_the_lines_byte_for_byte_and_every_reader_takes_both_forms(tmp_path):
    records = synthetic_records(3)
    run = _write_run(tmp_path / "run", records)
    plain = run.episodes_path.read_bytes()
    want = run.read_records()
    gz = compress_records(run.out_dir)
    assert gz.name == EPISODES_GZ_NAME and not run.episodes_path.exists()
    assert gzip.decompress(gz.read_bytes()) == plain  # the same lines, byte for byte
    raw = gz.read_bytes()
    assert raw[4:8] == b"\0\0\0\0" and not raw[3] & 0x08  # header mtime 0, no file name: reproducible bytes
    assert gzip_bytes(plain) == raw
    got = RunDirectory(run.out_dir).read_records()
    assert json.dumps(got, allow_nan=True) == json.dumps(want, allow_nan=True)
    assert json.dumps(read_records(gz), allow_nan=True) == json.dumps(want, allow_nan=True)  # a file, too
    assert RunDirectory(run.out_dir).done_keys() == {record_key(r) for r in records}


def test_a_compressed_folder_resumes_into_a_plain_file_and_compresses_again(tmp_path):
    records = synthetic_records(4)
    first, rest = records[:5], records[5:]
    run = _write_run(tmp_path / "run", first)
    compress_records(run.out_dir)
    resumed = RunDirectory(run.out_dir)  # what --resume does: repair, skip the done keys, append the rest
    resumed.repair()
    assert resumed.done_keys() == {record_key(r) for r in first}
    for r in rest:
        resumed.append(r)
    assert [p.name for p in episodes_files(run.out_dir)] == [EPISODES_GZ_NAME, EPISODES_NAME]
    assert [record_key(r) for r in resumed.read_records()] == [record_key(r) for r in records]
    compress_records(run.out_dir)  # both forms folded into one compressed file, in reading order
    assert [p.name for p in episodes_files(run.out_dir)] == [EPISODES_GZ_NAME]
    assert [record_key(r) for r in read_records(run.out_dir)] == [record_key(r) for r in records]


def test_merge_reads_compressed_shards_and_writes_either_form(tmp_path):
    records = synthetic_records(5)
    shards = _write_shards(tmp_path, records, 5, 2)
    compress_records(shards[0].out_dir)  # one shard compressed, one plain
    expected = sorted(records, key=lambda r: (r["task"], r["arm"], r["episode_id"]))
    stats = merge_runs([sh.out_dir for sh in shards], tmp_path / "merged", compress=True)
    assert stats == {"records": len(records), "duplicates": 0, "conflicts": 0}
    out = tmp_path / "merged"
    assert [p.name for p in episodes_files(out)] == [EPISODES_GZ_NAME]
    assert json.dumps(read_records(out), allow_nan=True) == json.dumps(expected, allow_nan=True)
    merge_runs([out], out)  # in place, back to the plain form: the compressed file goes
    assert [p.name for p in episodes_files(out)] == [EPISODES_NAME]
    assert json.dumps(read_records(out), allow_nan=True) == json.dumps(expected, allow_nan=True)


def test_a_cut_compressed_file_is_one_error_naming_it(tmp_path):
    run = _write_run(tmp_path / "run", synthetic_records(2))
    gz = compress_records(run.out_dir)
    gz.write_bytes(gz.read_bytes()[:-20])
    with pytest.raises(ValueError, match=r"episodes\.jsonl\.gz: not a whole gzip file"):
        run.read_records()
    gz.write_bytes(gzip_bytes(b'{"arm": "base"}'))  # no newline: a compressed file is written whole, never cut
    with pytest.raises(ValueError, match="no newline"):
        run.read_records()


def test_compress_refuses_a_half_written_last_line(tmp_path):
    run = _write_run(tmp_path / "run", synthetic_records(2))
    with open(run.episodes_path, "a") as f:
        f.write('{"arm": "base", "ta')
    with pytest.raises(ValueError, match="no newline"):
        compress_records(run.out_dir)
    assert run.episodes_path.exists() and not run.compressed_path.exists()
    with pytest.raises(ValueError, match="no episodes.jsonl"):
        compress_records(tmp_path / "empty")
