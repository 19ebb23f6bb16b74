"""Where everything lives in a store. The only place that spells out store paths.

A store holds one Zarr v3 group per dataset: Parquet tables under ``tables/``, the arrays
``features``, ``offsets``, ``text/``, ``states/`` and ``windows/<setting>_T<N>/`` (row w of each
window array is row w of its table), and ``manifest.json``, written last.
Details: docs/data.md#the-store.
"""

from __future__ import annotations

DEFAULT_STORE = "features.zarr"
MANIFEST = "manifest.json"
WRITER_LOCK = ".writer.lock"  # in the dataset directory: writers hold it (pipeline.store)
TABLES_DIR = "tables"
# a manifest checksum is a sha256 in bare hex, or this prefix and a crc32c in 8 hex digits (the
# features shards since the one-pass import: taken in memory as they are written)
CRC32C = "crc32c:"

FEATURES = "features"
OFFSETS = "offsets"
TEXT_GROUP = "text"
STATES_GROUP = "states"
STATE_ROWS = 6  # rows of a states/<name> entry: 3 "before" descriptions, then 3 "after"
WINDOWS_GROUP = "windows"

WINDOW_ARRAYS = ("obs", "text", "actions", "task", "split")
NORM_ARRAYS = ("obs_min", "obs_max", "text_min", "text_max")

# "fmb" (paper section IV-A): o_s is the first frame of the first action, o_g the last frame of
# the last action, each repeated M times so every setting has the same observation layout.
# "schema": SCHEMA's curation (pipeline.curation): o_s and o_g are the up to 3 frames around the
# first step's start and the last step's end, cut to the video, and their window arrays hold
# the frames' mean (M = 1 in the arrays: obs [W, 2, D]).
SCHEMA = "schema"
SETTINGS = ("pdpp", "kepp", "fmb", SCHEMA)
AVERAGED_SETTINGS = (SCHEMA,)  # settings whose obs arrays hold the mean of the listed frames
M_FRAMES = 3  # consecutive feature frames per observation (at most, for an averaged setting)
HORIZONS = range(3, 7)  # plan lengths T the model supports (docs/design.md §1: 3..6)


def obs_frames(setting: str) -> int:
    """M of a setting's window arrays: the frames concatenated in each observation (1 where
    the arrays hold the mean of the listed frames)."""
    return 1 if setting in AVERAGED_SETTINGS else M_FRAMES


def horizon_message(horizon: int) -> str:
    """The one line that rejects an unsupported horizon (it names the supported range)."""
    return (
        f"horizon T={horizon} is not supported: the model plans T in "
        f"{HORIZONS.start}..{HORIZONS.stop - 1}"
    )


def windows_name(setting: str, horizon: int) -> str:
    """``kepp``, 3 -> ``kepp_T3``: the key shared by the windows table and its arrays."""
    return f"{setting}_T{horizon}"


def windows_table(setting: str, horizon: int) -> str:
    """Table name of a windows table (``windows_kepp_T3``)."""
    return f"windows_{windows_name(setting, horizon)}"


def drops_table(setting: str, horizon: int) -> str:
    """Table name of the sidecar listing the videos a windows stage dropped."""
    return f"{windows_table(setting, horizon)}_drops"


def table_path(dataset: str, table: str) -> str:
    """Path of a table relative to the store root."""
    return f"{dataset}/{TABLES_DIR}/{table}.parquet"


def text_array(encoder: str) -> str:
    """Array path of an encoder's action text embeddings, relative to the dataset group."""
    return f"{TEXT_GROUP}/{encoder}"


def states_array(name: str) -> str:
    """Array path of imported state-description embeddings, relative to the dataset group."""
    return f"{STATES_GROUP}/{name}"


def states_table(name: str) -> str:
    """Table name of the texts behind ``states/<name>`` (``state_descriptions_<name>``)."""
    return f"state_descriptions_{name}"


def window_group(setting: str, horizon: int) -> str:
    """Group path of the materialised windows, relative to the dataset group."""
    return f"{WINDOWS_GROUP}/{windows_name(setting, horizon)}"
