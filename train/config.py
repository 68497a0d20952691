"""Configuration of one robot's online run: one dataclass per stage, gathered in RobotConfig."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from models.cell_counts import CellConfig
from models.device import check_device_setting, resolve_device
from models.photometric import PhotometricConfig
from models.topic_model import TopicModelConfig
from models.words import WordsConfig


@dataclass(frozen=True)
class TrainConfig:
    steps_per_frame: int = 4        # optimisation steps after each frame, on the replay buffer
    batch_cells: int = 128          # cells per step (BatchNorm needs real minibatches)
    newest_fraction: float = 0.5    # share of each batch drawn from the cells the newest frame touched
    min_cells: int = 16             # no step before the map holds this many cells
    lr: float = 6e-3
    beta1: float = 0.99             # AVITM's high-momentum Adam (a component-collapse guard)
    beta2: float = 0.999
    grad_clip: float = 20.0
    snapshot_every: int = 50        # frames between snapshots
    snapshot_cells: int = 4096      # cells a periodic snapshot re-infers at most (new and revisited first, then the
                                    # longest-unrefreshed) and samples for the descriptor; the final one does all
    checkpoint_every: int = 50      # frames between Lightning checkpoints (resume points)
    seed: int = 0
    threads: int = 1                # torch threads for the small model (more only adds spin-wait on 2 cores)
    progress: bool = True


@dataclass(frozen=True)
class RobotConfig:
    robot: str = "r00"
    vocab_path: str = ""            # a models.vocabulary.Vocabulary .npz (or pass vocab= to run_robot)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)   # the first step: colour and detail
                                    # normalised per camera (the mission vocabulary is built after it)
    words: WordsConfig = field(default_factory=WordsConfig)
    cells: CellConfig = field(default_factory=CellConfig)
    model: TopicModelConfig = field(default_factory=TopicModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    device: str = "auto"            # the Trainer, the CNN and the topic model: auto (the GPU where torch sees one,
                                    # else the CPU), cpu, cuda or cuda:N (models/device.py)

    def __post_init__(self):
        check_device_setting(self.device, "device")

    def to_dict(self) -> dict:
        return asdict(self)

    def result_settings(self, name: str = "device") -> dict:
        """What a run's result depends on, for cache keys: the settings, with the device as the kind it resolves
        to on this machine (auto and cpu compute the same on a CPU; a GPU rounds otherwise). `name`: the setting
        as its command spells it, for the error when this machine lacks the device."""
        return dict(self.to_dict(), device=resolve_device(self.device, name).type)
