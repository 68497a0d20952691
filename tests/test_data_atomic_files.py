"""Atomic writes with unique temp names: concurrent writers of one file never mix their bytes."""
import threading

import pytest

from data.atomic_files import atomic_write, atomic_write_bytes, exclusive_lock, unique_temp_path


def test_concurrent_writers_of_one_file_leave_one_whole_payload(tmp_path):
    path = tmp_path / "sub" / "shared.npz"
    size, writers = 1 << 20, 6
    errors = []

    def write(k):
        try:
            for _ in range(5):
                atomic_write_bytes(path, bytes([k]) * size)
        except Exception as e:  # noqa: BLE001 - reported by the assertion below
            errors.append(e)
    threads = [threading.Thread(target=write, args=(k,)) for k in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    data = path.read_bytes()
    assert len(data) == size and data == bytes([data[0]]) * size and data[0] < writers
    assert [p.name for p in path.parent.iterdir()] == ["shared.npz"]   # no temp file left behind


def test_failed_write_leaves_neither_file_nor_temp(tmp_path):
    def boom(tmp):
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")
    with pytest.raises(RuntimeError):
        atomic_write(tmp_path / "x.bin", boom)
    assert list(tmp_path.iterdir()) == []


def test_temp_names_are_unique_and_not_globbed_as_the_target_type(tmp_path):
    a, b = unique_temp_path(tmp_path / "s.npz"), unique_temp_path(tmp_path / "s.npz")
    assert a != b and a.parent == tmp_path and a.suffix == ".tmp"


def test_exclusive_lock_serialises_holders(tmp_path):
    inside, overlap = [], []

    def hold():
        with exclusive_lock(tmp_path / "v.npz"):
            inside.append(1)
            overlap.append(len(inside))
            threading.Event().wait(0.05)
            inside.pop()
    threads = [threading.Thread(target=hold) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert overlap == [1, 1, 1, 1] and (tmp_path / "v.npz.lock").is_file()
