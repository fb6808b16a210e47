"""Check the HTML pages of the executed notebooks in a real headless browser (``make check-html``).

For each page: Chromium (headless) loads it with the network cut off (the pages must not need
it: nbconvert embeds every figure as a data URI), a probe script counts the ``<img>`` elements
and how many decoded to a non-empty bitmap, and a screenshot is taken in the same load (the
probe's report is a hidden element, so the screenshot is the page's). A page passes when it
holds as many images as its notebook has image outputs, all of them loaded, each with an
alternative text that describes it (what ``coco_core.report.show`` writes; nbconvert's "No
description has been provided" stand-in, an empty one or a file name fails), and the
screenshot is not blank; the notebook's own image outputs must each carry that text too.
Without a Chromium on PATH (or in ``$CHROMIUM``) the check is skipped with a message saying
so, and exits 0; ``--require-browser`` makes that an error.
"""

from __future__ import annotations

import argparse
import html as html_lib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: what nbconvert writes into an <img> that has no alternative text
NBCONVERT_NO_ALT = "No description has been provided for this image"
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
IMAGE_TYPES = ("image/png", "image/jpeg", "image/svg+xml", "image/gif")
MARK = "coco-image-check"
#: after the load event (which waits for every image), writes {"images", "loaded", "broken"}
#: into the DOM, in a hidden element (it must not show in the screenshot)
PROBE = f"""<script>
window.addEventListener("load", () => {{
  const imgs = Array.from(document.images);
  const ok = imgs.filter(i => i.complete && i.naturalWidth > 0 && i.naturalHeight > 0);
  const out = document.createElement("pre");
  out.id = "{MARK}";
  out.hidden = true;
  out.textContent = JSON.stringify({{images: imgs.length, loaded: ok.length,
    broken: imgs.filter(i => !ok.includes(i)).map(i => (i.src || "").slice(0, 60)),
    alts: imgs.map(i => i.getAttribute("alt"))}});
  document.body.appendChild(out);
}});
</script>"""


def find_browser() -> str | None:
    """``$CHROMIUM``, else the first Chromium or Chrome on PATH."""
    if os.environ.get("CHROMIUM"):
        return os.environ["CHROMIUM"]
    return next((p for p in map(shutil.which, BROWSERS) if p), None)


def expected_images(notebook: Path) -> int:
    """Image outputs in an executed notebook: what its HTML page must show."""
    nb = json.loads(Path(notebook).read_text())
    return sum(
        any(t in out.get("data", {}) for t in IMAGE_TYPES)
        or "<img" in "".join(out.get("data", {}).get("text/html", ""))  # an animation
        for cell in nb["cells"]
        for out in cell.get("outputs", [])
    )


def _chromium(browser: str, profile_dir: Path, *args: str, timeout: float = 120) -> str:
    cmd = [
        browser,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--no-first-run",
        "--hide-scrollbars",
        "--host-resolver-rules=MAP * ~NOTFOUND",  # no network: a page must render offline
        f"--user-data-dir={profile_dir}",
        *args,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{Path(browser).name} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return proc.stdout


WINDOW = "--window-size=1280,4000"


def image_probe(browser: str, page: Path, workdir: Path, screenshot: Path | None = None) -> dict:
    """The probe's counts for ``page``, loaded from a copy with the probe appended; with
    ``screenshot``, that load also writes the screenshot (one Chromium start per page, not two;
    a Chromium that does not write it in that run is started again for it)."""
    text = Path(page).read_text(encoding="utf-8")
    probe_page = workdir / f"probe-{Path(page).name}"
    cut = text.rfind("</body>")
    probe_page.write_text(text[:cut] + PROBE + text[cut:] if cut >= 0 else text + PROBE, encoding="utf-8")
    shot = [] if screenshot is None else [f"--screenshot={Path(screenshot).resolve()}", WINDOW]
    for budget in (15_000, 60_000, 180_000):  # virtual ms; a loaded machine may need longer
        if screenshot is not None:
            Path(screenshot).unlink(missing_ok=True)
        dom = _chromium(
            browser,
            workdir / "profile",
            f"--virtual-time-budget={budget}",
            "--dump-dom",
            *shot,
            probe_page.resolve().as_uri(),
        )
        found = re.search(rf'<pre id="{MARK}"[^>]*>(.*?)</pre>', dom, re.S)
        if found:
            if screenshot is not None and not Path(screenshot).is_file():
                _chromium(browser, workdir / "profile", *shot, probe_page.resolve().as_uri())
            return json.loads(html_lib.unescape(found.group(1)))
    raise RuntimeError(f"{page}: the page never finished loading (no probe report after 3 tries)")


def alt_problems(alts: list[str | None], where: str) -> list[str]:
    """One problem per image whose alternative text is missing or says nothing (``alts``: the
    page's ``alt`` attributes, or a notebook's image outputs' texts, in order)."""
    from coco_core.report import check_alt

    problems = []
    for k, alt in enumerate(alts):
        try:
            if alt is None or NBCONVERT_NO_ALT in alt:
                raise ValueError("missing")
            check_alt(alt)
        except ValueError:
            problems.append(f"image {k + 1} {where} has no alternative text describing it (alt={alt!r})")
    return problems


def blank_share(png: Path) -> float:
    """Share of the screenshot's pixels equal to its most common colour (1.0: blank)."""
    from PIL import Image

    with Image.open(png) as im:
        colors = im.convert("RGB").getcolors(maxcolors=1 << 24)
    total = sum(c for c, _ in colors)
    return max(c for c, _ in colors) / total


def check_page(browser: str, page: Path, notebook: Path | None, screenshot: Path, workdir: Path) -> list[str]:
    """Problems found on one page (empty: it passes)."""
    problems = []
    screenshot.parent.mkdir(parents=True, exist_ok=True)
    probe = image_probe(browser, page, workdir, screenshot)
    want = expected_images(notebook) if notebook is not None and notebook.exists() else None
    if want is not None and probe["images"] != want:
        problems.append(f"{probe['images']} images on the page, its notebook has {want} image outputs")
    if probe["images"] == 0:
        problems.append("no image on the page")
    problems += alt_problems(probe.get("alts", []), "on the page")
    if notebook is not None and notebook.exists():
        from coco_core.report import image_alts

        problems += alt_problems(image_alts(notebook), "in the notebook")
    if probe["loaded"] != probe["images"]:
        problems.append(f"{probe['images'] - probe['loaded']} image(s) did not load: {probe['broken']}")
    share = blank_share(screenshot)
    if share > 0.998:  # a rendered notebook page is far from one colour
        problems.append(f"the screenshot is blank ({share:.1%} of its pixels one colour)")
    print(
        f"{page}: {probe['loaded']}/{probe['images']} images loaded, screenshot {screenshot} "
        f"({1 - share:.1%} non-background){'' if problems else ', ok'}"
    )
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.htmlcheck", description=__doc__.split("\n")[0])
    ap.add_argument("pages", type=Path, nargs="+", help="HTML pages (nbconvert of executed notebooks)")
    ap.add_argument("--notebooks", type=Path, default=None, help="folder of the notebooks they came from")
    ap.add_argument("--screenshots", type=Path, default=Path("build/html/screenshots"))
    ap.add_argument("--require-browser", action="store_true", help="fail instead of skipping without one")
    args = ap.parse_args(argv)
    browser = find_browser()
    if browser is None:
        msg = (
            "SKIPPED: the HTML check needs Chromium (Debian: apt-get install -y chromium, or set "
            f"$CHROMIUM); none of {', '.join(BROWSERS)} is on PATH. The pages were built, not checked."
        )
        print(msg, file=sys.stderr)
        return 1 if args.require_browser else 0
    failed = 0
    with tempfile.TemporaryDirectory(prefix="coco-htmlcheck-") as tmp:
        for page in args.pages:
            nb = args.notebooks / f"{page.stem}.ipynb" if args.notebooks else None
            problems = check_page(browser, page, nb, args.screenshots / f"{page.stem}.png", Path(tmp))
            for p in problems:
                print(f"{page}: FAIL: {p}", file=sys.stderr)
            failed += bool(problems)
    print(f"html check ({Path(browser).name}): {len(args.pages) - failed} of {len(args.pages)} pages pass")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
