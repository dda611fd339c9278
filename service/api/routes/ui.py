"""/ui: web pages served by the API (server-rendered Jinja2 templates + a little vanilla JS).

No build step and nothing loaded from the internet: the pages, their CSS and JS come from this
package, images from the API's own read-only routes, and the map is an SVG drawn here from the
tiles' geo-references (no web map tiles). A Content-Security-Policy of 'self' holds them to that.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import parse_qs, quote

from fastapi import APIRouter, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from starlette.concurrency import run_in_threadpool

from service.api.deps import (
    UI_COOKIE,
    Caller,
    SessionDep,
    SettingsDep,
    lookup_caller,
    request_token,
    same_site_write,
)
from service.api.evaluation_summary import duration_text, scene_seconds, summarize
from service.api.routes.artefacts import catalogue
from service.config import Settings
from service.crud import evaluations as eval_crud
from service.crud import gallery as gallery_crud
from service.crud import jobs as crud
from service.models.jobs import KIND_LOCALIZE, SUCCEEDED, TERMINAL_STATES

HERE = Path(__file__).resolve().parent.parent
templates = Jinja2Templates(directory=str(HERE / "templates"))
templates.env.filters["duration"] = duration_text
templates.env.globals["scene_seconds"] = scene_seconds
STATIC_DIR = HERE / "static"
STATIC_NAME = re.compile(r"^[a-z0-9_-]{1,40}\.(css|js|svg)$")
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
       "connect-src 'self'; form-action 'self'; base-uri 'none'; frame-ancestors 'none'")
ID = re.compile(r"^[0-9a-f]{32}$")
CANDIDATES = 3  # tiles shown beside each iteration's render

router = APIRouter(prefix="/ui", include_in_schema=False)


def _page(request: Request, name: str, status: int = 200, **context: Any) -> HTMLResponse:
    context.setdefault("signed_in", bool(request.cookies.get(UI_COOKIE)))
    resp = templates.TemplateResponse(request, name, context, status_code=status)
    resp.headers["Content-Security-Policy"] = CSP
    # A signed-in page must not be shown again from the browser's cache after the sign-out.
    resp.headers["Cache-Control"] = "no-store"
    return resp


def _viewer(request: Request, settings: Settings) -> Caller | RedirectResponse:
    """Who looks at a page: the signed-in caller (the key in the sign-in cookie), anyone in the
    open mode; else the sign-in page, which comes back here. The pages show what the API
    would: a client's own jobs, the admin everything."""
    token = request_token(request, None)
    caller = lookup_caller(settings, token) if token else None
    if caller is not None:
        return caller
    if not token and not settings.api_keys_required:
        return Caller()
    back = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    return RedirectResponse(f"/ui/login?next={quote(back)}", status_code=303)


def _next_page(target: str | None) -> str:
    """Where the sign-in returns to: a /ui page of this site, nothing else."""
    if target and target.startswith("/ui/") and "//" not in target and "\\" not in target:
        return target
    return "/ui/"


def _not_found(request: Request, what: str) -> HTMLResponse:
    return _page(request, "not_found.html", 404, what=what)


@router.get("", response_class=RedirectResponse)
def ui_root() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=307)


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request, settings: SettingsDep, next: str | None = None) -> HTMLResponse:
    """The sign-in form: an API key (or the admin token), kept in an HttpOnly cookie."""
    return _page(request, "login.html", next=_next_page(next),
                 required=settings.api_keys_required)


@router.post("/login", response_class=HTMLResponse, response_model=None)
async def login(request: Request, settings: SettingsDep) -> Response:
    form = parse_qs((await request.body()).decode("utf-8", "replace"))
    key = (form.get("key") or [""])[0].strip()
    target = _next_page((form.get("next") or [None])[0])
    if not same_site_write(request):
        return _page(request, "login.html", 403, next=target, required=True,
                     error="a sign-in must come from this site's own page")
    if not key or await run_in_threadpool(lookup_caller, settings, key) is None:
        return _page(request, "login.html", 401, next=target, required=True,
                     error="unknown or revoked key")
    resp = RedirectResponse(target, status_code=303)
    secure = request.url.scheme == "https" or (settings.public_base_url or "").startswith(
        "https:")
    resp.set_cookie(UI_COOKIE, key, httponly=True, samesite="strict", secure=secure, path="/")
    return resp


@router.post("/logout", response_class=HTMLResponse, response_model=None)
def logout(request: Request) -> Response:
    if not same_site_write(request):
        return _page(request, "login.html", 403, next="/ui/", required=True,
                     error="a sign-out must come from this site's own page")
    resp = RedirectResponse("/ui/login", status_code=303)
    resp.delete_cookie(UI_COOKIE, path="/")
    return resp


@router.get("/", response_class=HTMLResponse, response_model=None)
def jobs_page(request: Request, session: SessionDep, settings: SettingsDep) -> Response:
    """The jobs list and the upload form: the viewer's own jobs (all of them for the admin,
    or for anyone in the open mode)."""
    viewer = _viewer(request, settings)
    if isinstance(viewer, RedirectResponse):
        return viewer
    rows, total = crud.list_jobs(session=session, limit=100, offset=0,
                                 client_id=viewer.client_id)
    return _page(request, "jobs.html", jobs=rows, total=total)


@router.get("/static/{name}")
def static_file(name: str) -> FileResponse:
    if not STATIC_NAME.match(name) or not (STATIC_DIR / name).is_file():
        raise HTTPException(404, f"no static file {name!r}")
    media = {"css": "text/css", "js": "text/javascript", "svg": "image/svg+xml"}
    return FileResponse(STATIC_DIR / name, media_type=media[name.rsplit(".", 1)[1]],
                        headers={"Cache-Control": "no-cache"})


@router.get("/jobs/{job_id}", response_class=HTMLResponse, response_model=None)
def job_page(request: Request, job_id: Annotated[str, PathParam(max_length=64)],
             session: SessionDep, settings: SettingsDep) -> Response:
    """Live progress, then the views, the iterations, the ranking, the map and downloads."""
    viewer = _viewer(request, settings)
    if isinstance(viewer, RedirectResponse):
        return viewer
    job = crud.get_job(session=session, job_id=job_id, with_details=True) \
        if ID.match(job_id) else None
    if job is None or not viewer.owns(job.client_id):  # another client's: not found
        return _not_found(request, f"job {job_id}")
    ctx: dict[str, Any] = {"job": job, "terminal": job.state in TERMINAL_STATES,
                           "views": list(enumerate(job.images or []))}
    if job.kind == KIND_LOCALIZE and job.state == SUCCEEDED and job.result is not None:
        from worker.result import LocalizationResult

        result = LocalizationResult.from_json(job.result.payload or {})
        rendered = set(crud.render_iterations(session=session, job_id=job_id))
        its = _iterations(job_id, result, rendered, _min_inliers(job.options))
        wanted = {c["tile_id"] for it in its for c in it["candidates"]}
        known = gallery_crud.known_tile_ids(session=session, tile_ids=wanted)
        for it in its:
            for c in it["candidates"]:
                c["in_gallery"] = c["tile_id"] in known
        ctx.update(
            result=result,
            iterations=its,
            ranking=_ranking(result),
            map=map_model(result),
            downloads=sorted(catalogue(job, settings)),
        )
    return _page(request, "job.html", **ctx)


def _min_inliers(options: dict[str, Any]) -> int | None:
    from worker.options import resolve

    try:
        return resolve(options)["min_inliers"]
    except ValueError:
        return None


def _iterations(job_id: str, result: Any, rendered: set[int],
                min_inliers: int | None) -> list[dict[str, Any]]:
    """Each iteration's render (and ground mosaic), its top candidates, and the pictures of
    their verification against this iteration's views (the very matches that decided: which
    view, which extent, how many inliers). Results stored before the pictures were drawn from
    the verification (schema < 3) read the inliers of the next iteration instead."""
    its = result.iterations
    out = []
    for k, it in enumerate(its):
        nxt = its[k + 1] if k + 1 < len(its) else None
        own = it.match_views or {}
        cands = []
        for rank, tile in enumerate(it.ranking[:CANDIDATES], start=1):
            seen = own.get(tile.tile_id)
            inl = seen["inliers"] if seen else (nxt.inliers.get(tile.tile_id) if nxt else None)
            accepted = seen["accepted"] if seen else (
                nxt is not None and tile.tile_id in nxt.accepted)
            verified = seen["verified"] if seen else (
                inl is not None and min_inliers is not None and inl >= min_inliers)
            cands.append({"rank": rank, "tile_id": tile.tile_id, "score": tile.score,
                          "inliers": inl, "accepted": accepted, "verified": verified})
        matches = [{
            "tile_id": tile_id,
            "src": f"/jobs/{job_id}/artefacts/{Path(rel).stem}.png",
            **own.get(tile_id, {}),
        } for tile_id, rel in it.match_pictures.items()]
        out.append({
            "iteration": it.iteration,
            "render": f"/jobs/{job_id}/renders/{it.iteration}" if it.iteration in rendered
            else None,
            "mosaic": f"/jobs/{job_id}/artefacts/mosaic-T{it.iteration}.png"
            if it.mosaic_path else None,
            "candidates": cands,
            "matches": matches,
            "verified_next": bool(own) or nxt is not None,
        })
    return out


def _ranking(result: Any, n: int = 10) -> list[dict[str, Any]]:
    last = result.iterations[-1] if result.iterations else None
    return [{"rank": i, "tile": t, "inliers": last.inliers.get(t.tile_id) if last else None}
            for i, t in enumerate(result.ranking[:n], start=1)]


def _nice(x: float) -> float:
    """1, 2 or 5 times a power of ten, at most ``x``."""
    p = 10 ** math.floor(math.log10(x))
    return max(m * p for m in (1, 2, 5) if m * p <= x)


def map_model(result: Any, max_tiles: int = 10, width: int = 560,
              height: int = 420, margin: int = 24) -> dict[str, Any] | None:
    """North-up SVG geometry in metres around the fix: tile footprints, the fix and its
    uncertainty circle, a scale bar. None when nothing can be placed."""
    from worker.geo import latlon_to_offset
    from worker.geojson import tile_footprint

    tiles = [(i, t) for i, t in enumerate(result.ranking[:max_tiles], start=1)
             if t.lat is not None and t.lon is not None and t.extent_m]
    fix = result.location
    if not tiles and fix is None:
        return None
    lat0, lon0 = (fix.lat, fix.lon) if fix is not None else (tiles[0][1].lat, tiles[0][1].lon)
    polys = []
    for rank, t in tiles:
        try:
            ring = tile_footprint(t)
        except ValueError:
            continue
        pts = [latlon_to_offset(lat0, lon0, lat, lon) for lon, lat in ring[:-1]]
        cx, cy = latlon_to_offset(lat0, lon0, t.lat, t.lon)
        polys.append({"rank": rank, "tile_id": t.tile_id, "pts": pts, "c": (cx, cy)})
    xs = [p[0] for poly in polys for p in poly["pts"]] + [0.0]
    ys = [p[1] for poly in polys for p in poly["pts"]] + [0.0]
    r_m = float(fix.uncertainty_m) if fix is not None else 0.0
    xs += [-r_m, r_m]
    ys += [-r_m, r_m]
    span_x, span_y = max(max(xs) - min(xs), 1.0), max(max(ys) - min(ys), 1.0)
    scale = min((width - 2 * margin) / span_x, (height - 2 * margin - 20) / span_y)
    x0 = margin + (width - 2 * margin - span_x * scale) / 2 - min(xs) * scale
    y0 = margin + (height - 2 * margin - 20 - span_y * scale) / 2 + max(ys) * scale

    def px(e: float, n: float) -> tuple[float, float]:
        return round(x0 + e * scale, 2), round(y0 - n * scale, 2)

    bar_m = _nice(span_x / 4)
    return {
        "width": width, "height": height,
        "tiles": [{"rank": p["rank"], "tile_id": p["tile_id"],
                   "points": " ".join(f"{x},{y}" for x, y in (px(*q) for q in p["pts"])),
                   "label": px(*p["c"])} for p in polys],
        "fix": None if fix is None else {
            "xy": px(0.0, 0.0), "r": round(max(r_m * scale, 2.0), 2),
            "lat": fix.lat, "lon": fix.lon, "uncertainty_m": fix.uncertainty_m},
        "bar": {"m": bar_m, "px": round(bar_m * scale, 2), "x": margin, "y": height - margin},
        "centre": (lat0, lon0),
    }


@router.get("/evaluations/{evaluation_id}", response_class=HTMLResponse, response_model=None)
def evaluation_page(request: Request,
                    evaluation_id: Annotated[str, PathParam(max_length=64)],
                    session: SessionDep, settings: SettingsDep) -> Response:
    """Progress (scene counts, ETA, R@1 so far), R@1 per iteration, the metrics table, the
    error CDF and the R@K curve of a batch evaluation (the admin's, as on the API)."""
    viewer = _viewer(request, settings)
    if isinstance(viewer, RedirectResponse):
        return viewer
    ev = eval_crud.get_evaluation(session=session, evaluation_id=evaluation_id,
                                  with_scenes=True) if ID.match(evaluation_id) else None
    if ev is None or not (viewer.admin or viewer.sees_all):
        return _not_found(request, f"evaluation {evaluation_id}")
    summary = summarize(ev)
    done = [s for s in ev.scenes if s.state == "succeeded"]
    return _page(request, "evaluation.html", ev=ev, summary=summary,
                 terminal=ev.state in ("succeeded", "failed", "finished"),
                 cdf=error_cdf([s.error_m for s in done if s.error_m is not None]),
                 recall=recall_curve([s.rank for s in done]))


PLOT_W, PLOT_H, PLOT_M = 420, 240, 36


def _plot_xy(x: float, y: float, x_max: float, y_max: float) -> tuple[float, float]:
    return (round(PLOT_M + x / x_max * (PLOT_W - 2 * PLOT_M), 2),
            round(PLOT_H - PLOT_M - y / y_max * (PLOT_H - 2 * PLOT_M), 2))


def error_cdf(errors: list[float]) -> dict[str, Any] | None:
    """Empirical CDF of the metric fix errors as an SVG polyline (x: metres, y: fraction)."""
    if not errors:
        return None
    e = sorted(errors)
    x_max = max(e[-1], 1e-6) * 1.05
    pts = [_plot_xy(0.0, 0.0, x_max, 1.0)]
    for i, v in enumerate(e, start=1):
        pts += [_plot_xy(v, (i - 1) / len(e), x_max, 1.0), _plot_xy(v, i / len(e), x_max, 1.0)]
    return {"points": " ".join(f"{x},{y}" for x, y in pts), "x_max": x_max, "n": len(e),
            "w": PLOT_W, "h": PLOT_H, "m": PLOT_M}


def recall_curve(ranks: list[int | None], k_max: int = 10) -> dict[str, Any] | None:
    """R@K for K = 1..k_max in percent over the finished scenes."""
    if not ranks:
        return None
    vals = [100.0 * sum(1 for r in ranks if r is not None and r <= k) / len(ranks)
            for k in range(1, k_max + 1)]
    pts = [_plot_xy(k - 1, v, k_max - 1, 100.0) for k, v in enumerate(vals, start=1)]
    return {"points": " ".join(f"{x},{y}" for x, y in pts), "values": vals,
            "w": PLOT_W, "h": PLOT_H, "m": PLOT_M}


@router.get("/{rest:path}", response_class=HTMLResponse)
def unknown_page(request: Request, rest: str) -> HTMLResponse:
    """Any other /ui address: the 404 page, not a JSON error."""
    return _not_found(request, f"page /ui/{rest}")
