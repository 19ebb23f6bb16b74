"""Resumable HTTP downloads into ``<file>.part``, with retries and a progress bar.

Written by hand on ``requests`` because pooch (which the rest of ``pipeline.fetch`` uses for
hashing) downloads a file whole: its ``HTTPDownloader`` opens the output with ``"w+b"`` and
never sends a ``Range`` header, so a 10 GB archive cut off at 90 % starts again from zero.

Here a download appends to ``<file>.part``: when one exists, the request asks for
``Range: bytes=<size>-``. A ``206`` reply is written at the offset its ``Content-Range`` names
(a server may legally start earlier than asked; appending blindly would duplicate bytes); a
``200`` reply (the server ignores ranges) starts the file again; ``416`` with the same total
means the part is already complete. The part becomes ``<file>`` only when its length equals the
announced total. Transient failures (timeouts, dropped connections, 5xx) are retried with
exponential backoff; 4xx answers move on to the next URL at once. When every URL fails the
error is one line listing each URL and why.
"""

from __future__ import annotations

import errno
import re
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from schemas import CladDataError

CHUNK = 1 << 20
_CONTENT_RANGE = re.compile(r"bytes (\d+)-(\d+)/(\d+|\*)")
_PERMANENT = {400, 401, 403, 404, 410}


class DownloadError(CladDataError):
    """Every URL of an artifact failed, or the disk filled up."""


class _Transient(Exception):
    """Worth retrying the same URL (after a pause)."""


class _Permanent(Exception):
    """Retrying this URL will not help."""


@dataclass(frozen=True)
class DownloadOptions:
    """How hard to try."""

    retries: int = 4  # further tries per URL after the first, on transient failures
    backoff: float = 2.0  # seconds before the first retry; doubles each time
    timeout: float = 60.0  # seconds without a byte before a try is given up
    progress: bool = True  # a tqdm bar (bytes, rate, ETA) on stderr


def download(
    key: str, urls: Sequence[str], dest: Path, options: DownloadOptions = DownloadOptions()
) -> str:
    """Download ``dest`` from the first URL that works (resuming ``dest.part``); return it."""
    if not urls:
        raise DownloadError(key, "no URL to try: pass --mirror URL or --from FILE")
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    failures = []
    for url in urls:
        reason = _try_url(key, url, part, options)
        if reason is None:
            part.replace(dest)
            return url
        failures.append(f"{url} ({reason})")
    raise DownloadError(
        key, "every URL failed: " + "; ".join(failures) + "; try --mirror URL or --from FILE"
    )


def _try_url(key: str, url: str, part: Path, options: DownloadOptions) -> str | None:
    """None on success, else why this URL failed (after its retries)."""
    reason = "not tried"
    for attempt in range(options.retries + 1):
        if attempt:
            time.sleep(options.backoff * 2 ** (attempt - 1))
        try:
            _transfer(key, url, part, options)
            return None
        except _Permanent as exc:
            return str(exc)
        except _Transient as exc:
            reason = f"{exc}, after {attempt + 1} tries"
    return reason


def _transfer(key: str, url: str, part: Path, options: DownloadOptions) -> None:
    import requests

    offset = part.stat().st_size if part.exists() else 0
    headers = {"Range": f"bytes={offset}-"} if offset else {}
    try:
        with requests.get(url, headers=headers, stream=True, timeout=options.timeout) as reply:
            start, total = _start_and_total(reply, offset, part)
            if start is None:  # 416 on a complete part
                return
            _check_space(key, part, (total or 0) - start)
            _write(key, reply, part, start, total, options)
    except requests.Timeout as exc:
        raise _Transient(f"timed out after {options.timeout:g} s") from exc
    except requests.RequestException as exc:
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
        start, total = int(match[1]), match[3]
        if start > offset:
            part.unlink(missing_ok=True)
            raise _Transient(f"server resumed at byte {start}, after the {offset} we hold")
        return start, None if total == "*" else int(total)
    length = reply.headers.get("Content-Length")
    return 0, int(length) if length is not None and length.isdigit() else None


def _parse_total(content_range: str) -> int | None:
    match = re.fullmatch(r"bytes \*/(\d+)", content_range.strip())
    return int(match[1]) if match else None


def _write(key: str, reply, part: Path, start: int, total: int | None, options) -> None:
    from tqdm import tqdm

    mode = "r+b" if start and part.exists() else "wb"
    bar = tqdm(
        total=total, initial=start, unit="B", unit_scale=True, unit_divisor=1024,
        desc=key, disable=not options.progress, leave=False,
    )  # fmt: skip
    try:
        with open(part, mode) as out, bar:
            out.seek(start)
            out.truncate()
            for chunk in reply.iter_content(CHUNK):
                out.write(chunk)
                bar.update(len(chunk))
            written = out.tell()
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise DownloadError(
                key, f"no space left on device in {part.parent}; free space and re-run to resume"
            ) from None
        raise
    if total is not None and written != total:
        raise _Transient(f"connection closed at byte {written} of {total}")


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
