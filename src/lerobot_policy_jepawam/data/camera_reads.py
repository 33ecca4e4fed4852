"""A training run whose policy takes all it needs of the cameras from a feature cache reads no camera frame.

LeRobot 0.6.1's `DatasetReader.get_item` formats each sample's whole row, decoding every camera stored as images in
the parquet files, and decodes frame t of every video camera, whatever the policy reads. With `--policy.feature_cache`
jepa_wam reads Z_t and the target from the cache by the batch's `index` and no image at all, yet a MetaWorld run's
worker still decoded two 480-px frames a sample: 0.76 s a step against 0.49 s at 128 px (docs/metaworld.md).

The one handle lerobot-train gives a policy on its dataset is `dataset.meta`, which `make_policy` hands it as
`dataset_meta`: the very object the dataset's reader reads its metadata from (`reader._meta`), which holds nothing
that leads back to the reader. So the policy marks that metadata (`read_no_cameras`), and the reader built on it
reads no camera from where the plugin next holds that reader: its unpickling in a DataLoader worker, which
lerobot-train starts after it made the policy, by spawning (its default `--dataloader_multiprocessing_context`),
through `compat/delta_queries._restore`. There that one reader becomes a `CameraFreeReader`: rows come from a view
of the parquet columns without the cameras, no video camera is queried, and everything else is LeRobot's read
(state, action, `index`, task, padding flags). The process that made the policy keeps its reader as it was.

Nothing else changes. The policy's config keeps every camera feature (`make_policy` took them from the metadata's
features before the policy was made), so a checkpoint deploys on camera frames as before, and the normalisation
statistics keep theirs; another dataset in the process, `jepawam-cache`'s (it makes no policy), lerobot-train's
held-out eval split (its own metadata) and any other policy's run read as LeRobot does. pi05_jepa marks nothing:
PaliGemma encodes the current frames itself, and its cache already spares the t+δ frames
(`observation_delta_indices`).

Not covered: `--num_workers=0` and a `fork` context, where samples are read by the reader of the process that made
the policy, which the plugin is handed at no point before that reader formats its first row.
"""

from lerobot.datasets.dataset_reader import DatasetReader

# On the metadata instance, pickled with it into the workers; absent on every metadata our policies did not mark.
MARK = "_jepawam_cameras_from_cache"


def read_no_cameras(dataset_meta) -> None:
    """Have the DataLoader workers' readers of the dataset whose metadata this is read no camera."""
    setattr(dataset_meta, MARK, True)


def reads_no_cameras(dataset_meta) -> bool:
    return getattr(dataset_meta, MARK, False) is True


class CameraFreeReader(DatasetReader):
    """LeRobot's reader less every camera of the dataset, stored as images or as videos."""

    def _load_hf_dataset(self):
        return _without_camera_columns(super()._load_hf_dataset(), self._meta.camera_keys)

    def _get_query_timestamps(self, current_ts, query_indices=None) -> dict[str, list[float]]:
        return {}  # no video camera asked for: `_query_videos` decodes nothing


def without_cameras(reader: DatasetReader) -> DatasetReader:
    """`reader` turned into a `CameraFreeReader` where its metadata says so (`read_no_cameras`), else unchanged."""
    if type(reader) is not DatasetReader or not reads_no_cameras(reader._meta):
        return reader
    cameras = reader._meta.camera_keys
    if reader.delta_indices and set(cameras) & reader.delta_indices.keys():
        return reader  # frames at other times are asked for, which no policy that marks its metadata does
    reader.__class__ = CameraFreeReader
    if reader.hf_dataset is not None:
        reader.hf_dataset = _without_camera_columns(reader.hf_dataset, cameras)
    reader._image_transforms = None  # LeRobot's loop over the cameras would look them up in the sample
    return reader


def _without_camera_columns(hf_dataset, cameras: list[str]):
    """A view of `hf_dataset`'s other columns: a schema projection that keeps LeRobot's (per-column) transform."""
    keep = [column for column in hf_dataset.column_names if column not in cameras]
    return hf_dataset if len(keep) == len(hf_dataset.column_names) else hf_dataset.select_columns(keep)
