"""The mission vocabulary: built label-free from the first frames of every stream, cached, written by a CLI."""
import numpy as np
import pytest

from data.dataset import write_dataset
from models.vocabulary import VocabConfig, Vocabulary
from synthetic_frames import synthetic_frames
from train import vocab as tv

SMALL = tv.MissionVocabConfig(frames_per_stream=3, codebook=VocabConfig(num_visual_words=8, max_samples=1500))


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    root = tmp_path_factory.mktemp("mission")
    streams = {f"r{i:02d}": list(synthetic_frames(5, stream=f"r{i:02d}", x0=8.0 * i)) for i in range(3)}
    write_dataset(root / "ds", streams, name="syn")
    return root / "ds"


def test_mission_frames_are_the_first_of_every_stream_interleaved(mission):
    frames = list(tv.mission_frames([mission], 2))
    assert [(f.stream, f.index) for f in frames] == [("r00", 0), ("r01", 0), ("r02", 0),
                                                      ("r00", 1), ("r01", 1), ("r02", 1)]
    assert all(f.labels is None for f in frames)   # labels are never read


def test_mission_vocabulary_is_built_once_and_reused(mission, tmp_path):
    a = tv.mission_vocabulary([mission], SMALL, cache_dir=str(tmp_path / "cache"))
    b = tv.mission_vocabulary([mission], SMALL, cache_dir=str(tmp_path / "cache"))
    assert a.hash == b.hash and a.num_visual == 8
    assert len(list((tmp_path / "cache").glob("vocab-*.npz"))) == 1
    other = tv.mission_vocabulary([mission], tv.MissionVocabConfig(2, SMALL.codebook), cache_dir=str(tmp_path / "cache"))
    assert other.hash != a.hash                      # other survey frames, another codebook


def test_vocab_cli_writes_a_loadable_vocabulary(mission, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)   # its cache goes under the working folder
    out = tmp_path / "V.npz"
    assert tv.main(["--dataset", str(mission), "--out", str(out), "--frames-per-stream", "3",
                    "--visual-words", "8"]) == 0
    voc = Vocabulary.load(out)
    assert voc.num_visual == 8 and voc.hash in capsys.readouterr().out
    with pytest.raises(SystemExit):
        tv.main(["--dataset", str(tmp_path / "missing"), "--out", str(out)])
    with pytest.raises(SystemExit):
        tv.main(["--dataset", str(mission), "--out", str(out), "--frames-per-stream", "0"])
    assert np.isfinite(voc.centres).all()
