"""Where everything lives in a store. The only place that spells out store paths.

A store is a directory (default ``./features.zarr``) or an fsspec URL. It holds one or more
datasets; each dataset is a Zarr v3 group ``<store>/<dataset>`` whose tables are Parquet files
under ``<store>/<dataset>/tables/`` and whose arrays are:

``features``            float32 [total_frames, D]   all videos' frames, concatenated in the
                        order of the videos table
``offsets``             int64   [V + 1]             video i owns ``features[offsets[i]:offsets[i+1]]``
                        (an empty range: no features for that video)
``text/<encoder>``      float32 [A, Dt]             one embedding per action description
``states/<name>``       float32 [A, 6, Dd]          per action, 3 "before" then 3 "after" state
                        descriptions embedded (SCHEMA); their texts are the table
                        ``state_descriptions_<name>``
``windows/<name>/obs``      float32 [W, 2, M*D]     o_s and o_g, M frames concatenated (the
                        ``schema`` setting: the mean of the listed frames, [W, 2, D])
``windows/<name>/text``     float32 [W, 2, Dt]      N_s and N_g (first / last action texts)
``windows/<name>/actions``  int32   [W, T]
``windows/<name>/task``     int32   [W]
``windows/<name>/split``    int8    [W]             index into ``SPLITS``
``windows/<name>/{obs,text}_{min,max}`` float32     per-dimension min-max of the train split

``<name>`` is ``<setting>_T<N>`` and row w of every window array is row w of the Parquet table
``windows_<setting>_T<N>``. ``manifest.json`` in the dataset directory records each stage's
inputs, parameters and versions; it is written last, so a stage without an entry there is not
committed.
"""

from __future__ import annotations

DEFAULT_STORE = "features.zarr"
MANIFEST = "manifest.json"
WRITER_LOCK = ".writer.lock"  # in the dataset directory: writers hold it (pipeline.store)
TABLES_DIR = "tables"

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
