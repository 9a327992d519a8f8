"""The review browser: a small local web server for one workspace's QA outputs.

    serve(workspace_root, clips_index, port=8765, reviewer="ana")     # blocks; Ctrl-C stops it

One page (static/index.html, app.js, style.css) and a JSON API:

    GET  /api/clips        the clips index, each with its latest decision; progress; flags; subjects
    GET  /api/decisions    the latest decision per clip
    POST /api/decisions    {"clip": id, "verdict": "accept"|"reject", "note": text} -> appended to qa/decisions.jsonl
    GET  /files/<path>     a QA file named by the clips index (contact sheet, plot, frames, video)

The clips index is a list of dicts built from the render records (see `clip_entry`):
{"clip", "subject", "suspicion", "flags", "metrics", "sheet", "plot"} with sheet and plot as paths
relative to the workspace root (optional "frames": [paths], "video": path).

Security, for a server that reads a folder a reviewer points it at: it binds to 127.0.0.1 unless
told otherwise; /files/ serves only the exact relative paths the index names, after one decode,
and only when the resolved file lies inside the workspace (so `../`, absolute paths,
percent-encoded and double-encoded traversal and symlinks out of the workspace are all 404);
requests whose Host is not this server's are refused (DNS rebinding; a server bound to every
interface, 0.0.0.0, accepts any Host, as it is meant to be reached by other names); POST bodies must be JSON
(a cross-site form cannot send that without a CORS preflight, which is never granted), at most
MAX_BODY bytes (413), and name a known clip and verdict (400). The page shows notes with
textContent only, and a Content-Security-Policy forbids inline script.
"""

from __future__ import annotations

import getpass
import json
import posixpath
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

from .decisions import (VERDICTS, Decision, DecisionError, DecisionLogError, append_decision, decisions_path,
                        load_decisions, now)
from .errors import ClipsIndexError

STATIC = Path(__file__).resolve().parent / "static"
STATIC_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
                "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
                "/static/style.css": ("style.css", "text/css; charset=utf-8")}
CONTENT_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".mp4": "video/mp4",
                 ".wav": "audio/wav", ".json": "application/json", ".exr": "image/x-exr"}
MAX_BODY = 16 * 1024  # a decision is a few hundred bytes; a note at most a few KB
# A reviewer's browser holds a handful of connections; these bound what a slow or hostile client can
# hold: each connection's socket times out after IDLE_TIMEOUT_S without a byte, and past
# MAX_CONNECTIONS open at once a new one is answered 503 and closed, so threads cannot pile up.
IDLE_TIMEOUT_S = 30.0
MAX_CONNECTIONS = 64
DEFAULT_PORT = 8765
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
# "video": the overlay video (with sound); without one, "crop_video" and "audio": the crop and the
# clip's sound, which the page plays together so a reviewer can still check lip sync.
INDEX_PATH_KEYS = ("sheet", "plot", "video", "crop_video", "audio")
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self'; style-src 'self'; script-src 'self'; "
                               "frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


def clip_entry(clip: str, record: dict, render_dir: str, subject: str | None = None) -> dict:
    """One clips-index entry from a render_clip result, whose files lie in render_dir (a path
    relative to the workspace root, e.g. "render/<clip>")."""
    base = render_dir.rstrip("/")
    entry = {"clip": clip, "subject": subject if subject is not None else record.get("subject"),
             "suspicion": record.get("suspicion", 0.0), "flags": list(record.get("flags", [])),
             "metrics": record.get("metrics", {}), "sheet": f"{base}/{record['sheet']}",
             "plot": f"{base}/{record['plot']}",
             "frames": [f"{base}/{f['image']}" for f in record.get("sampled", [])
                        if isinstance(f, dict) and f.get("image")]}
    if record.get("video"):
        entry["video"] = f"{base}/{record['video']}"
    return entry


def byte_range(header: str | None, size: int) -> tuple[int, int] | tuple[()] | None:
    """A single `Range: bytes=a-b` (or `a-`, or `-n`) as (first, last) inclusive; () when it cannot be
    satisfied (it starts past the end); None for no header, a malformed one (RFC 9110: ignored, as
    `bytes=5-1` is) or one this server does not serve ranges for (several ranges): then the whole
    file is sent. Never raises, whatever the header holds."""
    if not header or not header.startswith("bytes=") or "," in header:
        return None
    start, _, end = header[len("bytes="):].strip().partition("-")

    def number(text: str) -> int | None:  # ASCII digits only; longer than any file: "past the end"
        return None if not (text.isascii() and text.isdigit()) else int(text) if len(text) <= 18 else 10 ** 18

    first, last = number(start), number(end)
    if (start and first is None) or (end and last is None) or (start == end == ""):
        return None
    if first is None:  # the last n bytes
        return (max(0, size - last), size - 1) if last > 0 and size else ()
    if last is not None and last < first:
        return None
    last = size - 1 if last is None else min(size - 1, last)
    return (first, last) if first < size else ()


def _safe_relative(path: str) -> str | None:
    """A normalised relative POSIX path, or None for anything that could step outside."""
    if not path or "\x00" in path or "\\" in path or path.startswith("/") or "%" in path:
        return None
    parts = path.split("/")
    if any(p in ("", ".", "..") for p in parts) or ":" in parts[0]:
        return None
    return posixpath.normpath(path)


def check_index(clips_index: list[dict]) -> list[dict]:
    """Validate the index: unique string clip ids, numeric suspicion, safe relative file paths."""
    seen: set[str] = set()
    out = []
    for row, entry in enumerate(clips_index):
        clip = entry.get("clip")
        if not isinstance(clip, str) or not clip:
            raise ClipsIndexError(f"clips index row {row}: no clip id")
        if clip in seen:
            raise ClipsIndexError(f"clips index row {row}: clip {clip!r} listed twice")
        seen.add(clip)
        for key in INDEX_PATH_KEYS:
            if entry.get(key) is not None and _safe_relative(entry[key]) is None:
                raise ClipsIndexError(f"clips index row {row} ({clip}): {key} {entry[key]!r} is not a relative path "
                                  f"inside the workspace")
        for path in entry.get("frames", []):
            if _safe_relative(path) is None:
                raise ClipsIndexError(f"clips index row {row} ({clip}): frame {path!r} is not a relative path")
        out.append({"clip": clip, "subject": entry.get("subject"), "suspicion": float(entry.get("suspicion") or 0.0),
                    "flags": [str(f) for f in entry.get("flags", [])], "metrics": dict(entry.get("metrics", {})),
                    **{k: entry[k] for k in INDEX_PATH_KEYS if entry.get(k) is not None},
                    "frames": list(entry.get("frames", []))})
    return sorted(out, key=lambda e: (-e["suspicion"], e["clip"]))


class ReviewState:
    """What the handlers share: the workspace, the index, the decision log (appends serialised)."""

    def __init__(self, workspace_root: Path, clips_index: list[dict], reviewer: str) -> None:
        self.root = Path(workspace_root).resolve()
        self.clips = check_index(clips_index)
        self.known = {c["clip"] for c in self.clips}
        self.files = {p for c in self.clips for p in [*(c.get(k) for k in INDEX_PATH_KEYS), *c["frames"]] if p}
        self.reviewer = reviewer
        self.log = decisions_path(self.root)
        self.lock = threading.Lock()
        load_decisions(self.log)  # an unusable log refuses the server at its start, in one line

    def decisions(self) -> dict[str, Decision]:
        with self.lock:
            return load_decisions(self.log)

    def progress(self, decisions: dict[str, Decision]) -> dict[str, int]:
        return {"reviewed": sum(1 for c in self.known if c in decisions), "total": len(self.known)}

    def resolve(self, relative: str) -> Path | None:
        """The file for a request path, or None unless the index names it and it lies in the workspace."""
        if relative not in self.files:
            return None
        path = (self.root / relative).resolve()
        if not path.is_relative_to(self.root) or not path.is_file():
            return None
        return path


class ReviewHandler(BaseHTTPRequestHandler):
    server_version = "vtfset-review"
    sys_version = ""
    state: ReviewState  # set on the subclass made by make_server
    timeout = IDLE_TIMEOUT_S  # StreamRequestHandler puts it on the socket

    def handle_one_request(self) -> None:
        """One request; whatever goes wrong in a handler becomes a 500 with a one-line reason (and
        one line on stderr), never a dropped connection and a traceback."""
        try:
            super().handle_one_request()
        except (TimeoutError, ConnectionError):
            self.close_connection = True
        except Exception as e:  # noqa: BLE001 - the server keeps serving every other request
            sys.stderr.write(f"review server: {self.command} {self.path!r}: {type(e).__name__}: {e}\n")
            self.close_connection = True
            try:
                self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"internal error ({type(e).__name__}); nothing was saved")
            except OSError:
                pass

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        if self.server.verbose:  # type: ignore[attr-defined]
            sys.stderr.write(f"{self.address_string()} {format % args}\n")

    # --- responses ---
    def _send(self, status: int, body: bytes, content_type: str, headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        for k, v in SECURITY_HEADERS.items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(status, json.dumps(obj, ensure_ascii=False).encode("utf-8"), "application/json; charset=utf-8")

    def _error(self, status: int, message: str) -> None:
        self._json(status, {"error": message})

    def _host_ok(self) -> bool:
        allowed = self.server.allowed_hosts  # type: ignore[attr-defined]
        hosts = self.headers.get_all("Host") or [""]
        return len(hosts) == 1 and (allowed is None or hosts[0] in allowed)

    def _same_origin(self) -> bool:
        """A browser says where a POST comes from: only this page may post decisions (another site
        open in the reviewer's browser must not). A client that sends no Origin (curl) is let in."""
        origin = self.headers.get("Origin")
        return origin is None or urlsplit(origin).netloc == self.headers.get("Host", "")

    # --- routes ---
    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        if not self._host_ok():
            return self._error(HTTPStatus.FORBIDDEN, "unexpected Host header")
        raw_path = urlsplit(self.path).path
        try:
            return self._get(raw_path)
        except DecisionLogError as e:  # the log became unreadable while serving: say so, keep serving
            return self._error(HTTPStatus.INTERNAL_SERVER_ERROR, str(e))

    def _get(self, raw_path: str) -> None:
        if raw_path in STATIC_FILES:
            name, content_type = STATIC_FILES[raw_path]
            return self._send(HTTPStatus.OK, (STATIC / name).read_bytes(), content_type)
        if raw_path == "/api/clips":
            return self._json(HTTPStatus.OK, self._clips())
        if raw_path == "/api/decisions":
            return self._json(HTTPStatus.OK, {c: d.__dict__ for c, d in self.state.decisions().items()
                                              if c in self.state.known})
        if raw_path.startswith("/files/"):
            return self._file(raw_path[len("/files/"):])
        return self._error(HTTPStatus.NOT_FOUND, "not found")

    def _clips(self) -> dict:
        decisions = self.state.decisions()
        clips = [{**c, "decision": decisions[c["clip"]].__dict__ if c["clip"] in decisions else None}
                 for c in self.state.clips]
        return {"reviewer": self.state.reviewer, "clips": clips, "progress": self.state.progress(decisions),
                "flags": sorted({f for c in self.state.clips for f in c["flags"]}),
                "subjects": sorted({c["subject"] for c in self.state.clips if c["subject"]}),
                "verdicts": list(VERDICTS)}

    def _file(self, encoded: str) -> None:
        # Decoded exactly once; a '%' left after that (double encoding) is refused by _safe_relative.
        try:
            relative = _safe_relative(unquote(encoded, errors="strict")) if encoded else None
        except UnicodeDecodeError:
            relative = None
        path = self.state.resolve(relative) if relative else None
        if path is None:
            return self._error(HTTPStatus.NOT_FOUND, "not found")
        content_type = CONTENT_TYPES.get(path.suffix.lower(), "application/octet-stream")
        body = path.read_bytes()
        wanted = byte_range(self.headers.get("Range"), len(body))
        if wanted is None:
            return self._send(HTTPStatus.OK, body, content_type, {"Accept-Ranges": "bytes"})
        if wanted == ():
            return self._send(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE, b"", content_type,
                              {"Content-Range": f"bytes */{len(body)}"})
        first, last = wanted  # the video player seeks by asking for byte ranges
        self._send(HTTPStatus.PARTIAL_CONTENT, body[first:last + 1], content_type,
                   {"Accept-Ranges": "bytes", "Content-Range": f"bytes {first}-{last}/{len(body)}"})

    def do_POST(self) -> None:
        if not self._host_ok():
            return self._error(HTTPStatus.FORBIDDEN, "unexpected Host header")
        if not self._same_origin():
            return self._error(HTTPStatus.FORBIDDEN, "a decision may only come from the review page itself")
        if urlsplit(self.path).path != "/api/decisions":
            return self._error(HTTPStatus.NOT_FOUND, "not found")
        length = self.headers.get("Content-Length")
        if length is None or not (length.isascii() and length.isdigit()):
            return self._error(HTTPStatus.LENGTH_REQUIRED, "a Content-Length is required")
        if int(length) > MAX_BODY:
            self.close_connection = True  # the unread body must not be parsed as the next request
            return self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"body over {MAX_BODY} bytes")
        body = self.rfile.read(int(length))
        if self.headers.get_content_type() != "application/json":
            return self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send the decision as application/json")
        try:
            fields = json.loads(body.decode("utf-8"))
            json.dumps(fields, ensure_ascii=False).encode("utf-8")  # a lone surrogate cannot be written
        except (UnicodeError, ValueError, RecursionError):  # ValueError: JSON's, and a 5000-digit integer's
            return self._error(HTTPStatus.BAD_REQUEST, "the body is not JSON text (UTF-8, not nested too deep)")
        if not isinstance(fields, dict) or set(fields) - {"clip", "verdict", "note"}:
            return self._error(HTTPStatus.BAD_REQUEST, "expected an object with clip, verdict and note")
        decision = Decision(clip=fields.get("clip"), verdict=fields.get("verdict"), note=fields.get("note", ""),
                            time=now(), reviewer=self.state.reviewer)
        try:
            with self.state.lock:
                append_decision(self.state.log, decision, self.state.known)
        except DecisionError as e:
            return self._error(HTTPStatus.BAD_REQUEST, str(e))
        except DecisionLogError as e:
            return self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"not saved: {e}")
        decisions = self.state.decisions()
        self._json(HTTPStatus.OK, {"decision": decision.__dict__, "progress": self.state.progress(decisions)})


class ReviewServer(ThreadingHTTPServer):
    daemon_threads = True
    verbose = False
    allowed_hosts: set[str] | None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._slots = threading.BoundedSemaphore(MAX_CONNECTIONS)

    def process_request(self, request, client_address) -> None:
        if not self._slots.acquire(blocking=False):
            try:
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def handle_error(self, request, client_address) -> None:
        """One line, not socketserver's traceback: a client that hangs up mid-request is routine."""
        error = sys.exc_info()[1]
        if self.verbose or not isinstance(error, (ConnectionError, TimeoutError)):
            sys.stderr.write(f"review server: {client_address[0]}: {type(error).__name__}: {error}\n")


def make_server(workspace_root: str | Path, clips_index: list[dict], host: str = "127.0.0.1",
                port: int = DEFAULT_PORT, reviewer: str | None = None, verbose: bool = False) -> ReviewServer:
    """A bound, not yet serving, review server (port 0 picks a free port: see server.server_address)."""
    state = ReviewState(Path(workspace_root), clips_index, reviewer or getpass.getuser())
    handler = type("BoundReviewHandler", (ReviewHandler,), {"state": state})
    server = ReviewServer((host, port), handler)
    server.verbose = verbose
    bound = server.server_address[1]
    names = {host, "127.0.0.1", "localhost", "[::1]"}
    server.allowed_hosts = {f"{name}:{bound}" for name in names} | ({name for name in names} if bound == 80 else set())
    if host in WILDCARD_HOSTS:
        server.allowed_hosts = None  # bound to every interface on purpose: any name may reach it
    return server


def serve(workspace_root: str | Path, clips_index: list[dict], host: str = "127.0.0.1", port: int = DEFAULT_PORT,
          reviewer: str | None = None, verbose: bool = False) -> None:
    """Serve until interrupted; prints the address to open."""
    server = make_server(workspace_root, clips_index, host, port, reviewer, verbose)
    url = f"http://{host}:{server.server_address[1]}/"
    print(f"review page: {url}  ({len(server.RequestHandlerClass.state.clips)} clips, reviewer "
          f"{server.RequestHandlerClass.state.reviewer!r}, decisions in {server.RequestHandlerClass.state.log}); "
          f"Ctrl-C stops", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
