"""Resumable HTTP downloads into ``<file>.part``: retried, capped, paced, and checked as they come.

Written on ``requests`` because pooch's ``HTTPDownloader`` downloads a file whole (no ``Range``
header). The server is not trusted: the body is never decoded, no file grows past
``Expected.max_bytes``, and a download has a deadline and each try a minimum rate.
Details: docs/reliability.md#fetching.
"""

from __future__ import annotations

import errno
import re
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from pipeline.fetch.content import HEAD, Expected, head_problem, header_problem
from schemas import CladDataError, InputError

CHUNK = 1 << 20
_CONTENT_RANGE = re.compile(r"bytes (\d+)-(\d+)/(\d+|\*)")
_PERMANENT = {400, 401, 403, 404, 410}


class DownloadError(CladDataError):
    """Every URL of an artifact failed, the deadline passed, or the disk filled up."""


class _Transient(Exception):
    """Worth retrying the same URL (after a pause)."""


class _Permanent(Exception):
    """Retrying this URL will not help."""


class _Late(Exception):
    """The whole download's deadline passed: no URL is tried any more."""


@dataclass(frozen=True)
class DownloadOptions:
    """How hard to try, and how long to put up with a server."""

    retries: int = 4  # further tries per URL after the first, on transient failures
    backoff: float = 2.0  # seconds before the first retry; doubles each time
    timeout: float = 60.0  # seconds without a byte before a try is given up
    deadline: float = 24 * 3600.0  # seconds for one artifact's whole download, every try included
    min_rate: float = 1024.0  # bytes/s over each rate_window of a try; slower is given up
    rate_window: float = 60.0  # seconds over which min_rate is judged
    max_bytes: int = 64 * 2**30  # cap on a download whose size neither lock nor registry knows
    progress: bool = True  # a tqdm bar (bytes, rate, ETA) on stderr

    def __post_init__(self) -> None:
        if self.retries < 0 or self.backoff < 0 or self.min_rate < 0:
            raise InputError("download", "retries, backoff and min_rate must be >= 0")
        if min(self.timeout, self.deadline, self.rate_window) <= 0 or self.max_bytes <= 0:
            raise InputError("download", "timeout, deadline, rate_window, max_bytes must be > 0")


class _Pace:
    """The whole download's deadline, and the minimum rate of the current try."""

    def __init__(self, key: str, part: Path, options: DownloadOptions):
        self.key, self.part, self.options = key, part, options
        self.end = time.monotonic() + options.deadline
        self.window_start, self.window_bytes = 0.0, 0

    def left(self) -> float:
        """Seconds before the deadline; ``_Late`` once it has passed."""
        left = self.end - time.monotonic()
        if left <= 0:
            raise _Late()
        return left

    def late(self) -> DownloadError:
        """The one line for a passed deadline (once the part file is closed)."""
        held = self.part.stat().st_size if self.part.exists() else 0
        kept = f"{self.part.name} ({held} bytes) is kept: re-run to resume"
        return DownloadError(
            self.key,
            f"not done within the deadline of {self.options.deadline:g} s (--deadline); "
            + (kept if held else "nothing was received"),
        )

    def begin(self) -> None:
        self.window_start, self.window_bytes = time.monotonic(), 0

    def tick(self, n: int) -> None:
        """After ``n`` more bytes: past the deadline, or slower than the minimum rate?"""
        self.left()
        self.window_bytes += n
        elapsed = time.monotonic() - self.window_start
        if elapsed >= self.options.rate_window:
            if self.window_bytes / elapsed < self.options.min_rate:
                raise _Transient(
                    f"slower than {self.options.min_rate:g} B/s over "
                    f"{self.options.rate_window:g} s (--min-rate)"
                )
            self.begin()


def download(
    key: str,
    urls: Sequence[str],
    dest: Path,
    expected: Expected,
    options: DownloadOptions = DownloadOptions(),
) -> str:
    """Download ``dest`` from the first URL that works (resuming ``dest.part``); return it."""
    if not urls:
        raise DownloadError(key, "no URL to try: pass --mirror URL or --from FILE")
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    pace = _Pace(key, part, options)
    failures = []
    for url in urls:
        try:
            reason = _try_url(url, part, expected, options, pace)
        except _Late:
            raise pace.late() from None
        if reason is None:
            part.replace(dest)
            return url
        failures.append(f"{url} ({reason})")
    raise DownloadError(
        key, "every URL failed: " + "; ".join(failures) + "; try --mirror URL or --from FILE"
    )


def _try_url(
    url: str, part: Path, expected: Expected, options: DownloadOptions, pace: _Pace
) -> str | None:
    """None on success, else why this URL failed (after its retries)."""
    reason = "not tried"
    for attempt in range(options.retries + 1):
        if attempt:
            pause = options.backoff * 2 ** (attempt - 1)
            time.sleep(min(pause, pace.left()))
        try:
            _transfer(url, part, expected, options, pace)
            return None
        except _Permanent as exc:
            return str(exc)
        except _Transient as exc:
            reason = f"{exc}, after {attempt + 1} tries"
    return reason


def _transfer(
    url: str, part: Path, expected: Expected, options: DownloadOptions, pace: _Pace
) -> None:
    import requests
    import urllib3

    offset = part.stat().st_size if part.exists() else 0
    if offset > expected.max_bytes:  # longer than the artifact can be: not a prefix of it
        part.unlink()
        offset = 0
    headers = {"Accept-Encoding": "identity"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
    timeout = min(options.timeout, pace.left())
    try:
        with requests.get(url, headers=headers, stream=True, timeout=timeout) as reply:
            start, total = _start_and_total(reply, offset, part)
            if start is None:  # 416 on a complete part
                return
            _check_reply(reply, expected, total)
            _check_space(pace.key, part, (total or 0) - start)
            _write(reply, part, start, total, expected, options, pace)
    except (requests.Timeout, urllib3.exceptions.TimeoutError) as exc:
        raise _Transient(f"timed out after {options.timeout:g} s") from exc
    except (requests.RequestException, urllib3.exceptions.HTTPError) as exc:
        raise _Transient(_short(exc)) from exc


def _start_and_total(reply, offset: int, part: Path) -> tuple[int | None, int | None]:
    """Where the reply's body goes in the part file, and the file's full length."""
    status = reply.status_code
    if status in _PERMANENT:
        raise _Permanent(f"HTTP {status} {reply.reason}")
    if status == 416:
        total = _parse_total(reply.headers.get("Content-Range", ""))
        if total is not None and total == offset:
            return None, total
        part.unlink(missing_ok=True)  # the part is longer than the file: start again
        raise _Transient("HTTP 416 on a stale partial file")
    if status >= 400:
        raise _Transient(f"HTTP {status} {reply.reason}")
    if status == 206:
        match = _CONTENT_RANGE.fullmatch(reply.headers.get("Content-Range", "").strip())
        if match is None:
            raise _Transient("206 reply without a usable Content-Range")
        start, length = int(match[1]), match[3]
        if start > offset:
            part.unlink(missing_ok=True)
            raise _Transient(f"server resumed at byte {start}, after the {offset} we hold")
        return start, None if length == "*" else int(length)
    length = reply.headers.get("Content-Length")
    return 0, int(length) if length is not None and length.isdigit() else None


def _check_reply(reply, expected: Expected, total: int | None) -> None:
    """Refuse, before writing, a reply whose headers say it is not the artifact."""
    headers = reply.headers
    problem = header_problem(
        expected, headers.get("Content-Type", ""), headers.get("Content-Encoding", "")
    )
    if problem is not None:
        raise _Permanent(problem)
    if total is not None and total > expected.max_bytes:
        raise _Permanent(f"announces {total} bytes, more than the {_cap(expected)}")


def _parse_total(content_range: str) -> int | None:
    match = re.fullmatch(r"bytes \*/(\d+)", content_range.strip())
    return int(match[1]) if match else None


def _write(
    reply, part: Path, start: int, total: int | None, expected: Expected, options, pace: _Pace
) -> None:
    from tqdm import tqdm

    mode = "r+b" if start and part.exists() else "wb"
    bar = tqdm(
        total=total, initial=start, unit="B", unit_scale=True, unit_divisor=1024,
        desc=pace.key, disable=not options.progress, leave=False,
    )  # fmt: skip
    head: bytes | None = None if start else b""  # a resumed head was judged when written
    try:
        with open(part, mode) as out, bar:
            out.seek(start)
            out.truncate()
            written = start
            for chunk in _body(reply, pace):
                if head is not None:
                    head = _judged(expected, head + chunk[: HEAD - len(head)], final=False)
                if written + len(chunk) > expected.max_bytes:
                    raise _Permanent(f"sent more than the {_cap(expected)}; stopped there")
                out.write(chunk)
                written += len(chunk)
                bar.update(len(chunk))
            if head is not None and (total is None or written >= total):
                _judged(expected, head, final=True)  # a file shorter than the sniffed head
    except _Permanent:
        part.unlink(missing_ok=True)  # not the artifact: nothing of it is worth resuming
        raise
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise DownloadError(
                pace.key,
                f"no space left on device in {part.parent}; free space and re-run to resume",
            ) from None
        raise
    if total is not None and written != total:
        raise _Transient(f"connection closed at byte {written} of {total}")


def _body(reply, pace: _Pace) -> Iterator[bytes]:
    """The body as sent (never decoded), as the bytes arrive, paced."""
    pace.begin()
    while chunk := reply.raw.read1(CHUNK, decode_content=False):
        pace.tick(len(chunk))
        yield chunk


def _judged(expected: Expected, head: bytes, final: bool) -> bytes | None:
    """None once the file's first bytes are judged to look like the artifact; else still head."""
    if len(head) < HEAD and not final:
        return head
    problem = head_problem(expected, head)
    if problem is not None:
        raise _Permanent(problem)
    return None


def _cap(expected: Expected) -> str:
    return f"{expected.max_bytes} bytes {expected.cap}"


def _check_space(key: str, part: Path, needed: int) -> None:
    free = shutil.disk_usage(part.parent).free
    if needed > free:
        raise DownloadError(
            key,
            f"needs {_gb(needed)} more but {part.parent} has {_gb(free)} free; "
            "free space or use --to on a larger disk",
        )


def _gb(n: int) -> str:
    return f"{n / 1e9:.2f} GB"


def _short(exc: Exception) -> str:
    """The last line of a requests error, without its nested reprs."""
    text = str(exc).split("(Caused by")[0].strip() or type(exc).__name__
    return " ".join(text.split())[:200]
