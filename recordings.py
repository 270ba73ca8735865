"""Demonstrations on disk, and the dataset training reads them through.

Three containers of episodes, each read lazily (opening an episode reads no frame; a training item reads its
own frames only), each an object with names(), shape(name) and read(name, start, stop) under ACT's names:
    episode directories   what `train.py collect` writes: one .npy file per array
    ACT/ALOHA .hdf5       ACT's sim data and real ALOHA recordings (needs the optional h5py; OpenCV for
                          JPEG-compressed frames)
    LeRobot datasets      v2.1 and v3.0, the hub's ALOHA data, read and written without the LeRobot library
                          (needs the optional pyarrow and PyAV)
Then EpisodeData: (episode, start step) -> qpos, images, the next k actions, is_pad, as ACT samples them.

Read top to bottom: episode files, LeRobot datasets, the training dataset. Bad input raises DatasetError,
one line naming the file or the value at fault. Imports numpy, torch and the standard library (and
interact.resize_images); each optional package only where it is used.
"""
import fractions
import glob
import io
import json
import os
import shutil

import numpy as np
import torch

from interact import resize_images

VERSIONS = ("v2.1", "v3.0")
CHUNKS_SIZE = 1000  # files per chunk directory (LeRobot's)
STATE, ACTION, IMAGES = "observation.state", "action", "observation.images."
MOTORS = [f"{side}_{j}" for side in ("left", "right") for j in
          ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]


class DatasetError(ValueError):
    """Bad data: a one-line message naming the dataset, the file or the value at fault."""


def first_line(exception):
    return str(exception).splitlines()[0] if str(exception) else ""


# ----------------------------------------------------------------------------------------------------
# Episode files, in ACT's HDF5 layout (real ALOHA recordings use it too):
#   observations/qpos (T, 14), observations/qvel (T, 14), action (T, 14) of any real dtype,
#   observations/images/<cam> (T, H, W, 3) uint8, or, in a recording made with compression, (T, L) uint8:
#   one JPEG byte string per frame, zero-padded to one length L, sim () bool.
# Two containers: `.hdf5` files (ACT, ALOHA; read with the optional h5py), and what `collect` writes, the
# same tree as a directory of .npy files (episode_000000/observations/images/top.npy, ...).


def write_episode(path, episode):
    """episode {name: array} -> the directory `path`, one name.npy per array ("/" in a name: a folder).
    Written into path.tmp and renamed, so a killed run leaves no partial episode."""
    tmp = path + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    for name, value in episode.items():
        file = os.path.join(tmp, *name.split("/")) + ".npy"
        os.makedirs(os.path.dirname(file), exist_ok=True)
        np.save(file, np.asarray(value))
    os.rename(tmp, path)


class NpyEpisode:
    """A directory episode. Each array's header is read once; rows are read with one seek and one read,
    not memory-mapped, so memory holds what was asked for and nothing more."""

    def __init__(self, path):
        self.path, self.arrays = path, {}  # name -> (file, dtype, shape, byte offset of row 0)
        for file in sorted(glob.glob(os.path.join(path, "**", "*.npy"), recursive=True)):
            header = np.load(file, mmap_mode="r")  # reads the header; dropped at once
            name = os.path.relpath(file, path)[:-len(".npy")].replace(os.sep, "/")
            if header.ndim > 1 and not header.flags.c_contiguous:
                raise DatasetError(f"{file} is stored in Fortran order; rows cannot be read one at a time "
                                   f"(np.save(np.ascontiguousarray(a)) writes it in C order)")
            self.arrays[name] = (file, header.dtype, header.shape, header.offset)
            del header

    def names(self):
        return list(self.arrays)

    def shape(self, name):
        return self.arrays[name][2]

    def read(self, name, start=None, stop=None):
        file, dtype, shape, offset = self.arrays[name]
        if not shape:
            return np.fromfile(file, dtype, count=1, offset=offset).reshape(())
        start, stop = start or 0, shape[0] if stop is None else stop
        row = int(np.prod(shape[1:], dtype=np.int64))
        data = np.fromfile(file, dtype, count=(stop - start) * row, offset=offset + start * row * dtype.itemsize)
        return data.reshape(stop - start, *shape[1:])


class HDF5Episode:
    """An ACT/ALOHA .hdf5 episode, read with h5py by slicing its datasets. The file is opened in the
    process that reads it (loader workers are separate processes, and an h5py handle cannot cross a fork
    or be pickled)."""

    def __init__(self, path):
        h5py = self.h5py(path)
        self.path, self.handle, self.pid, self.shapes, self.sim = path, None, None, {}, None
        with h5py.File(path, "r") as f:
            f.visititems(lambda name, item: self.shapes.__setitem__(name, item.shape)
                         if isinstance(item, h5py.Dataset) else None)
            if "sim" not in self.shapes:  # ACT keeps it as an attribute
                self.shapes["sim"], self.sim = (), np.array(bool(f.attrs.get("sim", False)))

    @staticmethod
    def h5py(path):
        try:
            import h5py
        except ImportError:
            raise DatasetError(f"{path} is an HDF5 episode; reading it needs h5py (pip install h5py)")
        return h5py

    def __getstate__(self):  # to a loader process: without the open file
        return {**self.__dict__, "handle": None, "pid": None}

    def file(self):
        if self.pid != os.getpid():
            self.handle, self.pid = self.h5py(self.path).File(self.path, "r"), os.getpid()
        return self.handle

    def names(self):
        return list(self.shapes)

    def shape(self, name):
        return self.shapes[name]

    def read(self, name, start=None, stop=None):
        if name == "sim" and self.sim is not None:
            return self.sim
        dataset = self.file()[name]
        return dataset[()] if not dataset.shape else dataset[start:stop]


def open_episode(path):
    """An episode file or directory -> an object with names(), shape(name) and read(name, start, stop)."""
    try:
        return HDF5Episode(path) if path.endswith(".hdf5") else NpyEpisode(path)
    except DatasetError:
        raise
    except Exception as e:  # truncated or foreign files
        raise DatasetError(f"cannot read episode {path}: {type(e).__name__}: {first_line(e)}") from e


def read_episode(path):
    """The whole episode as {name: array} (for tests and small tools; training reads lazily)."""
    episode = open_episode(path)
    return {name: episode.read(name) for name in episode.names()}


def decode_frame(frame, path):
    """One stored frame -> (H, W, 3) uint8: as is, or decoded from zero-padded JPEG bytes (ALOHA's
    compressed recordings) with OpenCV, the library ALOHA's own tools use, if it is installed."""
    if frame.ndim == 3:
        return frame
    try:
        import cv2
    except ImportError:
        raise DatasetError(f"{path} holds JPEG-compressed frames; decoding them needs OpenCV "
                           f"(pip install opencv-python-headless)")
    image = cv2.imdecode(frame, cv2.IMREAD_COLOR)  # trailing zero padding is ignored by the decoder
    if image is None:
        raise DatasetError(f"{path}: a compressed frame is not a JPEG image")
    return image  # channels in the order they were encoded in, as ALOHA's own loader


def episode_files(directory):
    """The episodes in `directory`: sub-directories holding action.npy, and .hdf5 files."""
    if glob.glob(os.path.join(directory, "*.npz")):
        raise DatasetError(f"{directory} holds .npz episodes, written by an older version of collect; they cannot "
                           f"be read lazily: delete them and collect again")
    dirs = [d for d in glob.glob(os.path.join(directory, "*"))  # (a .tmp one is an episode a crash cut short)
            if not d.endswith(".tmp") and os.path.isfile(os.path.join(d, "action.npy"))]
    return sorted(dirs + glob.glob(os.path.join(directory, "*.hdf5")))


# ----------------------------------------------------------------------------------------------------
# LeRobot datasets: the format of the hub's ALOHA data (the paper's sim human demonstrations, and most
# shared real ALOHA recordings). Two versions are in use, both read here:
#   v2.1  one parquet file and one mp4 per camera per episode; episode metadata in meta/episodes.jsonl
#   v3.0  many episodes per parquet and per mp4; episode metadata in meta/episodes/*/*.parquet
# The version is meta/info.json's "codebase_version". Names map as observation.state -> observations/qpos,
# action -> action, observation.images.<cam> (a "video" or an "image" feature) -> observations/images/<cam>.
# Only the low-dimensional columns are read up front; a frame is decoded when asked for, from the video at
# its timestamp (the nearest frame, within half a frame) or from its PNG bytes. LeRobotWriter writes
# collect's episodes as a v3.0 dataset (v2.1 too, for readers of lerobot 0.3): parquet data, an AV1 mp4
# per camera (a keyframe every 2 frames, as LeRobot encodes), info.json, the episodes and tasks parquet
# files, stats.json.


def pyarrow_parquet():
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError:
        raise DatasetError("reading or writing a LeRobot dataset needs pyarrow (pip install pyarrow)")
    return pyarrow, pyarrow.parquet


def pyav():
    try:
        import av
    except ImportError:
        raise DatasetError("LeRobot datasets' frames are decoded (and written) with PyAV (pip install av)")
    return av


def is_lerobot(directory):
    """Whether `directory` looks like a LeRobot dataset (it has a meta/ folder)."""
    return os.path.isdir(os.path.join(directory, "meta"))


def read_info(root):
    path = os.path.join(root, "meta", "info.json")
    if not os.path.isfile(path):
        raise DatasetError(f"{root} has a meta/ folder but no meta/info.json: not a LeRobot dataset")
    with open(path) as f:
        info = json.load(f)
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise DatasetError(f"{path}: codebase_version {version!r} is not supported, expected one of {list(VERSIONS)} "
                           f"(LeRobot's converters bring older datasets to v2.1 and v3.0)")
    return info


def open_episodes(root):
    """[LeRobotEpisode, ...] of the dataset at `root`, in episode order, from its episode metadata."""
    info = read_info(root)
    _, pq = pyarrow_parquet()
    if info["codebase_version"] == "v2.1":
        if not os.path.isfile(os.path.join(root, "meta", "episodes.jsonl")):
            raise DatasetError(f"{root}: no meta/episodes.jsonl, the episode metadata of a v2.1 dataset")
        with open(os.path.join(root, "meta", "episodes.jsonl")) as f:
            rows = [json.loads(line) for line in f if line.strip()]
    else:
        files = sorted(os.path.join(d, f) for d, _, fs in os.walk(os.path.join(root, "meta", "episodes"))
                       for f in fs if f.endswith(".parquet"))
        if not files:
            raise DatasetError(f"{root}: no meta/episodes/*/*.parquet, the episode metadata of a v3.0 dataset")
        rows = [r for path in files for r in pq.read_table(path).to_pylist()]
    cache, files = {}, OpenFiles()  # shared by the episodes: a data file's columns, read once; open files
    return [LeRobotEpisode(root, info, row, cache, files) for row in sorted(rows, key=lambda r: r["episode_index"])]


class OpenFiles:
    """The open files of a dataset (videos, parquet data files), at most `limit` at a time (the least recently
    used is closed): a video decoder holds several frames' buffers, so one per episode would make memory grow
    with the dataset. Per process: a loader worker opens its own."""

    def __init__(self, limit=4):
        self.limit, self.open, self.pid = limit, {}, os.getpid()

    def __getstate__(self):
        return {"limit": self.limit, "open": {}, "pid": None}

    def get(self, path, opener):
        """opener(path), made once while the file stays open: a tuple whose first item is the open file."""
        if self.pid != os.getpid():
            self.open, self.pid = {}, os.getpid()
        if path in self.open:
            self.open[path] = self.open.pop(path)  # now the most recently used
        else:
            if not os.path.isfile(path):
                raise DatasetError(f"{path} does not exist")
            self.open[path] = opener(path)
        while len(self.open) > self.limit:  # close the least recently used
            self.open.pop(next(iter(self.open)))[0].close()
        return self.open[path]


def open_video(path):
    """(PyAV container, its video stream) of the mp4 at `path`."""
    container = pyav().open(path)
    return container, container.streams.video[0]


def open_parquet(path):
    """(ParquetFile, the end row of each of its row groups) of the parquet file at `path`."""
    file = pyarrow_parquet()[1].ParquetFile(path)
    return file, np.cumsum([file.metadata.row_group(g).num_rows for g in range(file.num_row_groups)])


# LeRobot's statistics. Each episode's, of every feature but strings: min, max, mean, std (over the frames),
# count (the frames), and the quantiles q01, q10, q50, q90, q99; of an image or video feature per channel, shape
# (3, 1, 1), in [0, 1], over the pixels of about 100 evenly spaced frames (count: those frames). The dataset's
# (stats.json) aggregate the episodes': min of the minima, max of the maxima, the pooled mean and std, and
# each quantile's mean over the episodes weighted by their counts (LeRobot's aggregate_stats). v3.0 keeps each
# episode's as columns "stats/<feature>/<stat>" of the episodes parquet file, v2.1 as meta/episodes_stats.jsonl
# (without quantiles, as lerobot 0.3 writes them). LeRobot estimates the quantiles from a 5000-bin histogram;
# here they are exact, which differs from its estimate by at most a bin, (max - min) / 5000.
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def feature_stats(x, quantiles=True):
    """LeRobot's statistics of x (n, ...) over its first axis: {stat: array of x's trailing shape, or (1,)}."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)  # (n, d)
    stats = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    if quantiles:  # with fewer than 2 values LeRobot gives the mean for each
        stats.update({k: np.quantile(x, q, axis=0) if len(x) > 1 else stats["mean"] for k, q in QUANTILES.items()})
    return stats


def sample_frame_indices(n):
    """LeRobot's frames for an image feature's statistics: about n^0.75 of n, at least 100 (or all), at most 10,000."""
    m = max(min(100, n), min(int(n ** 0.75), 10_000))
    return np.round(np.linspace(0, n - 1, m)).astype(int)


def image_stats(frames, quantiles=True):
    """LeRobot's statistics of an image feature, frames (T, H, W, 3) uint8: per channel, (3, 1, 1), in [0, 1]."""
    sample = frames[sample_frame_indices(len(frames))]  # (m, H, W, 3)
    h, w = sample.shape[1:3]
    if max(h, w) >= 300:  # LeRobot's downsampling of large frames to about 150 pixels on the long side
        step = int(w / 150) if w > h else int(h / 150)
        sample = sample[:, ::step, ::step]
    return {k: np.array([len(sample)]) if k == "count" else (v / 255).reshape(3, 1, 1)  # count: frames, not pixels
            for k, v in feature_stats(sample.reshape(-1, 3), quantiles).items()}


def aggregate_stats(episodes):
    """[{feature: {stat: array}}, ...] per episode -> the dataset's {feature: {stat: array}}, as LeRobot aggregates."""
    out = {}
    for key in episodes[0]:
        parts = [e[key] for e in episodes]
        counts = np.array([p["count"][0] for p in parts], np.float64)  # (E,)
        total = counts.sum()
        weight = lambda v: counts.reshape(-1, *[1] * (v.ndim - 1)) / total  # (E, 1, ...) over stacked stats
        means = np.stack([p["mean"] for p in parts])
        mean = (means * weight(means)).sum(0)
        variance = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * weight(means)).sum(0)
        out[key] = {"min": np.min([p["min"] for p in parts], 0), "max": np.max([p["max"] for p in parts], 0),
                    "mean": mean, "std": np.sqrt(variance), "count": np.array([int(total)])}
        for q in QUANTILES:
            if all(q in p for p in parts):
                values = np.stack([p[q] for p in parts])
                out[key][q] = (values * weight(values)).sum(0)
    return out


def as_lists(stats):  # {feature: {stat: array}} -> the same with lists, for JSON and parquet
    return {key: {k: np.asarray(v).tolist() for k, v in feature.items()} for key, feature in stats.items()}


def read_stats(root, version):
    """The dataset's own mean and std of observation.state and action, as LeRobot reads them, or None: v2.1 from
    meta/episodes_stats.jsonl (aggregated), v3.0 from meta/stats.json (also a v2.1 dataset's fallback)."""
    stats, per_episode = None, os.path.join(root, "meta", "episodes_stats.jsonl")
    if version == "v2.1" and os.path.isfile(per_episode):
        with open(per_episode) as f:
            rows = [json.loads(line)["stats"] for line in f if line.strip()]
        features = [k for k in (STATE, ACTION) if rows and all(k in r for r in rows)]
        if features:
            stats = aggregate_stats([{k: {s: np.asarray(v) for s, v in r[k].items()} for k in features} for r in rows])
    elif os.path.isfile(os.path.join(root, "meta", "stats.json")):
        with open(os.path.join(root, "meta", "stats.json")) as f:
            stats = json.load(f)
    if stats is None or not all(k in stats and {"mean", "std"} <= set(stats[k]) for k in (STATE, ACTION)):
        return None
    return {f"{name}_{m}": np.asarray(stats[key][m], np.float32) for name, key in (("qpos", STATE), ("action", ACTION))
            for m in ("mean", "std")}


class LeRobotEpisode:
    """One episode of a LeRobot dataset, with the interface of the episode files above."""

    def __init__(self, root, info, row, cache, files):
        self.root, self.info, self.index, self.cache, self.files = root, info, int(row["episode_index"]), cache, files
        self.path = f"{root} (episode {self.index})"
        self.length, self.fps = int(row["length"]), float(info["fps"])
        self.v3 = info["codebase_version"] == "v3.0"
        self.row = row
        self.cameras = {key[len(IMAGES):]: key for key, f in info["features"].items()
                        if key.startswith(IMAGES) and f["dtype"] in ("video", "image")}
        self.frames = None  # this episode's rows of the data file: low-dimensional columns

    # -- the episode interface

    def names(self):
        return ["observations/qpos", "action", *(f"observations/images/{c}" for c in self.cameras)]

    def shape(self, name):
        if name in ("observations/qpos", "action"):
            return (self.length, self.info["features"][STATE if name != "action" else ACTION]["shape"][0])
        feature = self.info["features"][self.key(name)]
        shape, names = feature["shape"], feature.get("names") or []
        h, w = (shape[1], shape[2]) if names[:1] == ["channels"] or (shape[0] == 3 and shape[2] != 3) else shape[:2]
        return (self.length, h, w, 3)

    def read(self, name, start=None, stop=None):
        start, stop = start or 0, self.length if stop is None else stop
        if name in ("observations/qpos", "action"):
            return self.data()[STATE if name != "action" else ACTION][start:stop]
        key = self.key(name)
        return np.stack([self.frame(key, t) for t in range(start, stop)])

    # -- reading

    def key(self, name):
        cam = name.rsplit("/", 1)[-1]
        if cam not in self.cameras:
            raise DatasetError(f"{self.path} has no camera {cam!r}; it has {sorted(self.cameras)}")
        return self.cameras[cam]

    def data_file(self):
        if self.v3:
            chunk, file = self.row["data/chunk_index"], self.row["data/file_index"]
            return self.info["data_path"].format(chunk_index=chunk, file_index=file)
        return self.info["data_path"].format(episode_chunk=self.index // CHUNKS_SIZE, episode_index=self.index)

    def data(self):
        """{column: array} of this episode's rows: state and action (T, 14) float32, timestamp (T,), and "row"
        (T,), each frame's row in the data file."""
        if self.frames is None:
            path = os.path.join(self.root, self.data_file())
            if path not in self.cache:
                if not os.path.isfile(path):
                    raise DatasetError(f"{self.path}: its data file {path} does not exist")
                _, pq = pyarrow_parquet()
                table = pq.read_table(path, columns=[STATE, ACTION, "timestamp", "episode_index", "index"])
                self.cache[path] = {c: np.asarray(table.column(c).to_pylist()) for c in table.column_names}
            columns = self.cache[path]
            if self.v3:
                lo, hi = int(self.row["dataset_from_index"]), int(self.row["dataset_to_index"])
                rows = np.flatnonzero((columns["index"] >= lo) & (columns["index"] < hi))
                if len(rows) != hi - lo or len(rows) != self.length:
                    raise DatasetError(f"{self.path}: rows {lo}..{hi} (index) of {self.length} frames expected in {path}, "
                                       f"which holds index {columns['index'].min()}..{columns['index'].max() + 1}")
            else:
                rows = np.flatnonzero(columns["episode_index"] == self.index)
                if len(rows) != self.length:
                    raise DatasetError(f"{self.path}: {self.length} frames expected in {path}, it has {len(rows)}")
            self.frames = {STATE: columns[STATE][rows].astype(np.float32), ACTION: columns[ACTION][rows].astype(np.float32),
                           "timestamp": columns["timestamp"][rows].astype(np.float64), "row": rows}
        return self.frames

    def frame(self, key, t):
        """Frame t of camera `key`, (H, W, 3) uint8."""
        if self.info["features"][key]["dtype"] == "image":
            return self.image_frame(key, t)
        if self.v3:
            chunk, file = self.row[f"videos/{key}/chunk_index"], self.row[f"videos/{key}/file_index"]
            rel = self.info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
            offset = float(self.row[f"videos/{key}/from_timestamp"])  # where the episode starts in the file
        else:
            rel = self.info["video_path"].format(episode_chunk=self.index // CHUNKS_SIZE, video_key=key,
                                                 episode_index=self.index)
            offset = 0.0
        path = os.path.join(self.root, rel)
        container, stream = self.files.get(path, open_video)
        return nearest_frame(container, stream, offset + float(self.data()["timestamp"][t]), 0.5 / self.fps, path)

    def image_frame(self, key, t):
        """Frame t of an image feature: its PNG bytes read from the one row group of the data file that holds it."""
        path = os.path.join(self.root, self.data_file())
        row = int(self.data()["row"][t])  # the frame's row in the file
        file, ends = self.files.get(path, open_parquet)
        group = int(np.searchsorted(ends, row, side="right"))  # the row group that holds the row
        cell = file.read_row_group(group, columns=[key]).column(key)[row - (ends[group - 1] if group else 0)]
        return decode_png(cell.as_py()["bytes"], path)


def nearest_frame(container, stream, time, tolerance, path):
    """The frame of `stream` nearest to `time` (s): seek back to the keyframe at or before it, decode forward.
    An error if none is within `tolerance` (half a frame: v3.0's summed offsets drift a little in long files)."""
    container.seek(max(0, int(round(time / stream.time_base))), stream=stream, backward=True, any_frame=False)
    best = None
    for frame in container.decode(stream):
        gap = frame.time - time
        if best is None or abs(gap) < abs(best[0]):
            best = (gap, frame)
        if gap > tolerance:
            break
    if best is None or abs(best[0]) > tolerance:
        found = "no frame" if best is None else f"the nearest at {time + best[0]:.4f} s"
        raise DatasetError(f"{path}: no frame within {tolerance:.4f} s of {time:.4f} s ({found})")
    return best[1].to_ndarray(format="rgb24")


def decode_png(data, path):
    av = pyav()
    with av.open(io.BytesIO(data), format="png_pipe") as container:
        for frame in container.decode(video=0):
            return frame.to_ndarray(format="rgb24")
    raise DatasetError(f"{path}: an image feature's bytes hold no PNG frame")


class LeRobotWriter:
    """Episodes ({"observations/qpos", "action": (T, 14), "observations/images/<cam>": (T, H, W, 3) uint8}) ->
    a LeRobot dataset at `root`, written into root.tmp and renamed when closed, so a killed run leaves none."""

    def __init__(self, root, task, cameras, image_size, fps=50, version="v3.0", robot_type="aloha"):
        if version not in VERSIONS:
            raise DatasetError(f"version must be one of {list(VERSIONS)}, got {version!r}")
        pyarrow_parquet(), pyav()
        self.root, self.tmp, self.task, self.cameras, self.fps, self.version = root, root + ".tmp", task, cameras, fps, version
        self.h, self.w = image_size
        self.robot_type = robot_type
        shutil.rmtree(self.tmp, ignore_errors=True)
        os.makedirs(os.path.join(self.tmp, "meta"))
        self.episodes, self.rows, self.total = [], [], 0
        self.episode_stats = []  # per episode, {feature: {stat: array}} (LeRobot's statistics, above)
        self.video = {}  # v3.0: one open mp4 per camera, every episode appended
        self.data_path = ("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet" if version == "v3.0" else
                          "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
        self.video_path = ("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if version == "v3.0" else
                           "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")

    def open_video(self, path):
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1's banner and warnings off; errors still print
        av = pyav()
        os.makedirs(os.path.dirname(path), exist_ok=True)
        container = av.open(path, "w")
        stream = container.add_stream("libsvtav1", rate=self.fps, options={"g": "2", "crf": "30", "preset": "12"})
        stream.width, stream.height, stream.pix_fmt = self.w, self.h, "yuv420p"
        stream.time_base = fractions.Fraction(1, self.fps)
        return container, stream

    def add(self, episode):
        e, qpos, action = len(self.episodes), episode["observations/qpos"], episode["action"]
        t = len(action)
        from_timestamp = self.total / self.fps if self.version == "v3.0" else 0.0  # where it starts in its mp4
        for cam in self.cameras:
            key = IMAGES + cam
            frames = episode[f"observations/images/{cam}"]
            if self.version == "v3.0":
                if key not in self.video:
                    self.video[key] = self.open_video(os.path.join(self.tmp, self.video_path.format(
                        video_key=key, chunk_index=0, file_index=0)))
                container, stream = self.video[key]
            else:
                container, stream = self.open_video(os.path.join(self.tmp, self.video_path.format(
                    episode_chunk=e // CHUNKS_SIZE, video_key=key, episode_index=e)))
            av, first = pyav(), round(from_timestamp * self.fps)  # the frames' numbers in their file
            for n, image in enumerate(frames):
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
                frame.pts = first + n  # in the stream's time base, 1 / fps
                container.mux(stream.encode(frame))
            if self.version != "v3.0":
                container.mux(stream.encode())
                container.close()
        rows = {STATE: qpos.astype(np.float32), ACTION: action.astype(np.float32),
                "timestamp": (np.arange(t) / self.fps).astype(np.float32), "frame_index": np.arange(t),
                "episode_index": np.full(t, e), "index": self.total + np.arange(t), "task_index": np.zeros(t, np.int64),
                "next.done": np.arange(t) == t - 1}
        self.rows.append(rows)
        quantiles = self.version == "v3.0"
        stats = {k: feature_stats(v, quantiles) for k, v in rows.items()}
        stats.update({IMAGES + cam: image_stats(episode[f"observations/images/{cam}"], quantiles) for cam in self.cameras})
        self.episode_stats.append(stats)
        meta = {"episode_index": e, "tasks": [self.task], "length": t}
        if self.version == "v3.0":
            meta.update({"data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": self.total,
                         "dataset_to_index": self.total + t, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            for cam in self.cameras:
                meta.update({f"videos/{IMAGES + cam}/chunk_index": 0, f"videos/{IMAGES + cam}/file_index": 0,
                             f"videos/{IMAGES + cam}/from_timestamp": from_timestamp,
                             f"videos/{IMAGES + cam}/to_timestamp": from_timestamp + t / self.fps})
            meta.update({f"stats/{key}/{k}": v for key, feature in as_lists(stats).items() for k, v in feature.items()})
        else:
            self.write_rows([rows], self.data_path.format(episode_chunk=e // CHUNKS_SIZE, episode_index=e))
        self.episodes.append(meta)
        self.total += t

    def write_rows(self, rows, rel):
        pa, pq = pyarrow_parquet()
        path = os.path.join(self.tmp, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        columns = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
        arrays = {k: (pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]) if v.ndim == 2 else pa.array(v))
                  for k, v in columns.items()}
        pq.write_table(pa.table(arrays), path)

    def features(self):
        low = {"dtype": "float32", "shape": [14], "names": {"motors": MOTORS}}
        video_info = {"video.height": self.h, "video.width": self.w, "video.codec": "av1", "video.pix_fmt": "yuv420p",
                      "video.is_depth_map": False, "video.fps": self.fps, "video.channels": 3, "has_audio": False}
        scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}
        return {STATE: low, ACTION: low,
                **{IMAGES + c: {"dtype": "video", "shape": [self.h, self.w, 3], "names": ["height", "width", "channels"],
                                "info": video_info} for c in self.cameras},
                "timestamp": scalar("float32"), "frame_index": scalar("int64"), "episode_index": scalar("int64"),
                "index": scalar("int64"), "task_index": scalar("int64"), "next.done": scalar("bool")}

    def close(self):
        pa, pq = pyarrow_parquet()
        for container, stream in self.video.values():
            container.mux(stream.encode())
            container.close()
        meta = os.path.join(self.tmp, "meta")
        n = len(self.episodes)
        info = {"codebase_version": self.version, "robot_type": self.robot_type, "total_episodes": n,
                "total_frames": self.total, "total_tasks": 1, "chunks_size": CHUNKS_SIZE, "fps": self.fps,
                "splits": {"train": f"0:{n}"}, "data_path": self.data_path, "video_path": self.video_path,
                "features": self.features()}
        if self.version == "v3.0":
            info.update({"data_files_size_in_mb": 100, "video_files_size_in_mb": 200})
            self.write_rows(self.rows, self.data_path.format(chunk_index=0, file_index=0))
            columns = {k: [e[k] for e in self.episodes] for k in self.episodes[0]}
            os.makedirs(os.path.join(meta, "episodes", "chunk-000"))
            pq.write_table(pa.table(columns), os.path.join(meta, "episodes", "chunk-000", "file-000.parquet"))
            # the task string is the table's index, as pandas writes it (LeRobot reads it with pandas)
            pandas = {"index_columns": ["task"], "column_indexes": [], "pandas_version": "2.2.0", "creator": {},
                      "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                   "numpy_type": "int64", "metadata": None},
                                  {"name": "task", "field_name": "task", "pandas_type": "unicode",
                                   "numpy_type": "object", "metadata": None}]}
            table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([self.task])})
            pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas)}), os.path.join(meta, "tasks.parquet"))
        else:
            with open(os.path.join(meta, "episodes.jsonl"), "w") as f:
                f.writelines(json.dumps(e) + "\n" for e in self.episodes)
            with open(os.path.join(meta, "tasks.jsonl"), "w") as f:
                f.write(json.dumps({"task_index": 0, "task": self.task}) + "\n")
            with open(os.path.join(meta, "episodes_stats.jsonl"), "w") as f:  # v2.1 keeps no stats.json
                f.writelines(json.dumps({"episode_index": e, "stats": as_lists(stats)}) + "\n"
                             for e, stats in enumerate(self.episode_stats))
        with open(os.path.join(meta, "info.json"), "w") as f:
            json.dump(info, f, indent=4)
        if self.version == "v3.0":
            with open(os.path.join(meta, "stats.json"), "w") as f:
                json.dump(as_lists(aggregate_stats(self.episode_stats)), f, indent=4)
        shutil.rmtree(self.root, ignore_errors=True)
        os.rename(self.tmp, self.root)


# ----------------------------------------------------------------------------------------------------
# The training dataset: every item is an episode and a uniformly random start step, with the next k actions padded past
# the episode's end (ACT's sampling). Only the low-dimensional arrays (qpos, actions: 112 bytes a step)
# are held in memory; each item reads its own frames from disk, and resizes them to the training size.


def check_episode(path, episode, cameras):
    """Reads an episode's qpos and action (T, 14) of any real dtype, finite, as float32, and checks that
    each camera has T frames, (T, H, W, 3) uint8 or (T, L) uint8 JPEG bytes, without reading them. A
    one-line error names the file (and the frame)."""
    names, arrays = episode.names(), {}
    for key in ("observations/qpos", "action"):
        if key not in names:
            raise DatasetError(f"{path} has no {key!r}; expected ACT's layout ({', '.join(sorted(names))} found)")
        value = episode.read(key)
        if value.ndim != 2 or value.shape[1] != 14 or not np.issubdtype(value.dtype, np.number):
            raise DatasetError(f"{path}: {key} must be (T, 14) numbers, got {value.shape} {value.dtype}")
        bad = np.flatnonzero(~np.isfinite(value).all(1))
        if bad.size:
            raise DatasetError(f"{path}: {key} has NaN or inf at frame {bad[0]} ({bad.size} frames in all)")
        if arrays and len(value) != len(arrays["observations/qpos"]):
            raise DatasetError(f"{path}: action has {len(value)} frames but observations/qpos has {len(arrays['observations/qpos'])}")
        arrays[key] = value.astype(np.float32)
    t = len(arrays["action"])
    for cam in cameras:
        key = f"observations/images/{cam}"
        if key not in names:
            present = sorted(n.rsplit("/", 1)[1] for n in names if n.startswith("observations/images/"))
            raise DatasetError(f"{path} has no images for camera {cam!r}; it has {present}")
        shape = episode.shape(key)
        if shape[:1] != (t,) or len(shape) not in (2, 4) or (len(shape) == 4 and shape[3] != 3):
            raise DatasetError(f"{path}: {key} must be ({t}, H, W, 3) uint8 frames or ({t}, L) JPEG bytes, got {shape}")
    return arrays


class RunningStats:
    """Per-dimension mean and std over all frames, accumulated an episode at a time (float64 sums)."""

    def __init__(self):
        self.n, self.sum, self.sum_sq = 0, 0.0, 0.0

    def add(self, x):  # (T, A)
        x = x.astype(np.float64)
        self.n, self.sum, self.sum_sq = self.n + len(x), self.sum + x.sum(0), self.sum_sq + (x * x).sum(0)

    def mean_std(self):
        mean = self.sum / self.n
        return mean.astype(np.float32), np.sqrt(np.maximum(self.sum_sq / self.n - mean ** 2, 0)).astype(np.float32)


class EpisodeData(torch.utils.data.Dataset):
    """The episodes of a directory. An item (episode, t) -> qpos (14,), images (n_cam, 3, H, W) in [0, 1]
    at `image_size` (default: as recorded), actions (k, 14) and is_pad (k,); qpos and actions not yet
    normalised. Frames are read when an item asks for them, and resized by area averaging."""

    def __init__(self, directory, cameras, chunk_size=50, image_size=None):
        given_stats = None
        if os.path.isdir(directory) and is_lerobot(directory):  # a LeRobot dataset (v2.1, v3.0)
            self.episodes = open_episodes(directory)
            files = [e.path for e in self.episodes]
            given_stats = read_stats(directory, self.episodes[0].info["codebase_version"]) if self.episodes else None
        else:
            files = episode_files(directory) if os.path.isdir(directory) else []
            self.episodes = [open_episode(f) for f in files]
        if not files:
            raise DatasetError(f"no episodes (episode directories, *.hdf5 or a LeRobot dataset) in {directory!r}; "
                               f"run `python train.py collect` first")
        self.files, self.cameras, self.chunk_size = files, tuple(cameras), chunk_size
        qpos_stats, action_stats = RunningStats(), RunningStats()
        self.qpos, self.actions = [], []
        for path, episode in zip(files, self.episodes):
            arrays = check_episode(path, episode, self.cameras)
            self.qpos.append(arrays["observations/qpos"])
            self.actions.append(arrays["action"])
            qpos_stats.add(arrays["observations/qpos"])
            action_stats.add(arrays["action"])
        (qpos_mean, qpos_std), (action_mean, action_std) = qpos_stats.mean_std(), action_stats.mean_std()
        if given_stats is not None:  # the dataset's own statistics, as LeRobot uses them
            qpos_mean, qpos_std, action_mean, action_std = (given_stats[k] for k in
                                                            ("qpos_mean", "qpos_std", "action_mean", "action_std"))
        self.stats = {"qpos_mean": qpos_mean, "qpos_std": np.clip(qpos_std, 1e-2, None),
                      "action_mean": action_mean, "action_std": np.clip(action_std, 1e-2, None)}
        self.lengths = np.array([len(a) for a in self.actions])
        first = self.frame(0, self.cameras[0], 0)
        self.recorded_size = first.shape[:2]
        self.image_size = tuple(image_size or self.recorded_size)

    def frame(self, e, cam, t):  # (H, W, 3) uint8 as recorded
        return decode_frame(self.episodes[e].read(f"observations/images/{cam}", t, t + 1)[0], self.files[e])

    def __len__(self):
        return len(self.files)

    def __getitem__(self, item):
        e, t = item
        k, length = self.chunk_size, self.lengths[e]
        chunk = np.zeros((k, 14), np.float32)
        n = min(k, length - t)
        chunk[:n] = self.actions[e][t:t + n]
        frames = np.stack([self.frame(e, cam, t) for cam in self.cameras])  # (n_cam, H, W, 3)
        images = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(255)  # (n_cam, 3, H, W)
        return (torch.from_numpy(self.qpos[e][t]), resize_images(images, self.image_size), torch.from_numpy(chunk),
                torch.from_numpy(np.arange(k) >= n))

    def sample_items(self, batch_size, generator):
        """batch_size uniformly random (episode, start step) pairs."""
        eps = torch.randint(len(self.episodes), (batch_size,), generator=generator).tolist()
        return [(e, int(torch.randint(int(self.lengths[e]), (1,), generator=generator))) for e in eps]

    def sample(self, batch_size, generator):
        """A batch, read in this process: qpos (B, 14), images (B, n_cam, 3, H, W), actions (B, k, 14), is_pad (B, k)."""
        return collate_items([self[item] for item in self.sample_items(batch_size, generator)])


def collate_items(items):
    return tuple(torch.stack(column) for column in zip(*items))


class StepBatches(torch.utils.data.Sampler):
    """The items of each training step from `start` to `steps`, drawn from that step's own generator
    (step_seed), so the batches do not depend on --workers and a resumed run draws what it would have."""

    def __init__(self, dataset, batch_size, seed, rank, start, steps):
        self.dataset, self.batch_size, self.seed, self.rank, self.start, self.steps = dataset, batch_size, seed, rank, start, steps

    def __len__(self):
        return self.steps - self.start

    def __iter__(self):
        for step in range(self.start, self.steps):
            yield self.dataset.sample_items(self.batch_size, torch.Generator().manual_seed(step_seed(self.seed, self.rank, step)))


def loader_worker_init(_):
    """A loader process reads and resizes frames with ONE thread: torch's thread pool in each worker
    would fight the trainer's for the same cores (measured: a second 2-thread torch process beside a
    2-core training made it 10x slower)."""
    torch.set_num_threads(1)


def batches(dataset, batch_size, seed, rank, start, steps, workers=0):
    """Each step's batch, in step order: read in this process (workers=0) or by `workers` loader
    processes ahead of the trainer."""
    return iter(torch.utils.data.DataLoader(
        dataset, batch_sampler=StepBatches(dataset, batch_size, seed, rank, start, steps), num_workers=workers,
        collate_fn=collate_items, worker_init_fn=loader_worker_init, prefetch_factor=2 if workers else None))


def step_seed(seed, rank, step):
    """Every step's randomness (batch, dropout, CVAE noise) is derived from (seed, rank, step), so an
    interrupted run resumes exactly and DDP ranks draw different batches."""
    return (seed * 1_000_003 + rank * 10_007 + step) % (2 ** 63)
