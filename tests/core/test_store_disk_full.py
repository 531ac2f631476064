"""The atomic writes of core/store on a real, full tmpfs: DiskFull names the file and the bytes it needed, the old
file stays whole, no temporary is left, and the space a failed write took is free again."""
import os
import shutil

import pytest
import torch

from omp_bench.core import store


@pytest.fixture
def full_disk(tmpfs, tmp_path):
    """A 1 MiB tmpfs holding state.json and log.jsonl, then filled to its last byte by a file `filler`."""
    disk = tmpfs(tmp_path / "disk", 1)
    store.atomic_write_json(disk / "state.json", {"epoch": 1})
    store.append_jsonl(disk / "log.jsonl", {"epoch": 1})
    fill(disk)
    return disk


def fill(disk) -> None:
    """A file `filler` that takes the disk's last byte."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        while True:
            os.write(fd, b"x" * 4096)
    except OSError:
        pass
    finally:
        os.close(fd)


def test_an_atomic_write_on_a_full_disk_is_one_line_and_leaves_the_old_file(full_disk):
    with pytest.raises(store.DiskFull) as exc:
        store.atomic_write_json(full_disk / "state.json", {"epoch": 2, "pad": "x" * 20_000})
    assert str(exc.value).startswith(f"no space left on device to write {full_disk / 'state.json'}: it needs ")
    assert "free there" in str(exc.value) and len(str(exc.value).splitlines()) == 1
    assert store.read_json_or_empty(full_disk / "state.json") == {"epoch": 1}
    assert sorted(p.name for p in full_disk.iterdir()) == ["filler", "log.jsonl", "state.json"]


def test_an_append_on_a_full_disk_leaves_no_torn_line(full_disk):
    with pytest.raises(store.DiskFull, match="log.jsonl: it needs 20024 bytes"):
        store.append_jsonl(full_disk / "log.jsonl", {"epoch": 2, "pad": "x" * 20_000})
    assert (full_disk / "log.jsonl").read_text() == '{"epoch": 1}\n'  # cut back to its last whole line


def test_a_checkpoint_on_a_full_disk_names_its_size_and_gives_its_space_back(full_disk):
    """torch.save given a path keeps the half-written file open in its exception's frames, so removing it would not
    free its space (and the status written next fails too): store writes through a file it closes first."""
    (full_disk / "filler").unlink()
    free = shutil.disk_usage(full_disk).free
    state = {"weights": torch.zeros(2**20)}  # 4 MiB, four times the disk
    with pytest.raises(store.DiskFull, match=r"latest.pt: it needs 4\.2 MB, "):
        store.atomic_torch_save(state, full_disk / "latest.pt")
    assert shutil.disk_usage(full_disk).free == free
    assert sorted(p.name for p in full_disk.iterdir()) == ["log.jsonl", "state.json"]


@pytest.mark.parametrize("room", [0, 96 * 1024], ids=["full", "nearly-full"])
def test_a_video_on_a_full_disk_is_disk_full_not_a_truncated_file_renamed_into_place(full_disk, room):
    """imageio ignores ffmpeg's exit code: on a nearly full disk the cut-off MP4 (no index: unplayable) was renamed
    into place; on a full one the broken pipe to ffmpeg came out as a traceback."""
    import numpy as np

    from omp_bench.run import video

    os.truncate(full_disk / "filler", os.path.getsize(full_disk / "filler") - room)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for _ in range(40)]  # noise: about 0.5 MB
    with pytest.raises(store.DiskFull, match="no space left on device to write .*v.mp4"):
        video.write_mp4(frames, full_disk / "v.mp4")
    assert sorted(p.name for p in full_disk.iterdir()) == ["filler", "log.jsonl", "state.json"]


def test_a_dataset_on_a_full_disk_is_disk_full_naming_it(full_disk):
    import numpy as np

    from omp_bench.data.zarr_io import write_dataset

    arrays = {"point_cloud": np.random.default_rng(0).normal(size=(300, 256, 6)).astype(np.float32),
              "state": np.zeros((300, 9), np.float32), "action": np.zeros((300, 4), np.float32)}
    with pytest.raises(store.DiskFull, match=f"no space left on device to write {full_disk / 'd.zarr'}: "):
        write_dataset(full_disk / "d.zarr", arrays, np.array([300]))


def test_a_folder_on_a_full_disk_is_disk_full_and_leaves_the_old_folder(full_disk):
    """store.replacing_dir (a policy's export, a dataset): the failed folder's temporary is gone, the old folder
    whole. A DiskFull of a write inside names that file and its size; a bare ENOSPC is DiskFull for the folder."""
    (full_disk / "filler").unlink()
    with store.replacing_dir(full_disk / "export") as tmp:
        store.atomic_write_json(tmp / "config.json", {"export": 1})
    fill(full_disk)
    with pytest.raises(store.DiskFull, match=r"\.export\.\w+\.tmp/model\.bin: it needs 20000 bytes"):
        with store.replacing_dir(full_disk / "export") as tmp:
            store.atomic_write_bytes(tmp / "model.bin", b"w" * 20_000)
    with pytest.raises(store.DiskFull, match=f"no space left on device to write {full_disk / 'export'}: "):
        with store.replacing_dir(full_disk / "export") as tmp:
            (tmp / "model.bin").write_bytes(b"w" * 20_000)
    assert sorted(p.name for p in full_disk.iterdir()) == ["export", "filler", "log.jsonl", "state.json"]
    assert [p.name for p in (full_disk / "export").iterdir()] == ["config.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert (full_disk / "export").stat().st_mode & 0o777 == 0o777 & ~umask  # not mkdtemp's 0700
    assert store.read_json_or_empty(full_disk / "export" / "config.json") == {"export": 1}


def test_a_figure_on_a_full_disk_is_disk_full_not_an_oserror(full_disk):
    """report/plots.save_figure writes through store.replacing. Before, its own temporary-then-rename let
    matplotlib's OSError out as a traceback."""
    from omp_bench.report.plots import pyplot, save_figure

    fig, ax = pyplot().subplots()
    ax.imshow(__import__("numpy").random.default_rng(0).random((200, 200)))  # noise: a PNG of tens of kB
    with pytest.raises(store.DiskFull, match=f"no space left on device to write {full_disk / 'curves.png'}: "):
        save_figure(fig, full_disk / "curves")
    assert sorted(p.name for p in full_disk.iterdir()) == ["filler", "log.jsonl", "state.json"]
