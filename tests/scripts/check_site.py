"""Open pages of the built site in headless Chromium, offline, and check what a reader sees.

    python tests/scripts/check_site.py SITE_DIR

For each page (index, the problem class, the worked examples, the portfolio, getting
started, and every notebook's page), at a 1280 x 900 window: the math was typeset
(every `arithmatex` span holds a MathJax element and no raw `\\[`, `\\(` is left in
the text), the notebooks' figures are there, every image loaded
(`naturalWidth > 0`), every script, stylesheet and font came from the site itself
(the browser resolves no other host), and no code block or equation is cut off at
the right edge (code wraps; a wide equation scrolls in its own box). CI runs it after
`mkdocs build` (`.ci/run`); it prints one line per check and "N passed, N failed".

Needs `selenium` and the system's Chromium and chromedriver (Debian: `chromium`,
`chromium-driver`).
"""

import functools
import http.server
import shutil
import sys
import threading
from pathlib import Path

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.support.ui import WebDriverWait

# the notebooks' pages, executed at build time (docs/hooks.py); all but the last draw
# figures
NOTEBOOKS = "quickstart robot investment chemostat portfolio monte_carlo tuning".split()
NOTEBOOK_PAGES = tuple(f"notebooks/{name}/index.html" for name in NOTEBOOKS)
FIGURE_PAGES = NOTEBOOK_PAGES[:-1]
PAGES = (
    "index.html",
    "problem/index.html",
    "examples/index.html",
    "portfolio/index.html",
    "getting-started/index.html",
    *NOTEBOOK_PAGES,
)
MATH_PAGES = (
    "problem/index.html",
    "examples/index.html",
    "portfolio/index.html",
    "getting-started/index.html",
    "notebooks/portfolio/index.html",
)

# What the page shows, read from the DOM once MathJax has finished.
REPORT = """
const text = el => el ? el.innerText : "";
const body = document.querySelector("article") || document.body;
const prose = body.cloneNode(true);
prose.querySelectorAll("pre, code").forEach(e => e.remove());
const spans = [...document.querySelectorAll(".arithmatex")];
const imgs = [...document.images];
const origin = location.origin;
const res = performance.getEntriesByType("resource");
const content = document.querySelector(".md-content").getBoundingClientRect();
const cut = [];
for (const e of document.querySelectorAll("pre > code")) {
  if (e.scrollWidth > e.clientWidth + 1) cut.push("code: " + e.innerText.slice(0, 60));
}
for (const e of document.querySelectorAll("mjx-container[display='true']")) {
  const box = e.parentElement;
  const scrolls = ["auto", "scroll"].includes(getComputedStyle(box).overflowX) ||
                  ["auto", "scroll"].includes(getComputedStyle(e).overflowX);
  if (e.scrollWidth > e.clientWidth + 1 && !scrolls) cut.push("math: " + text(box).slice(0, 60));
  if (box.getBoundingClientRect().right > content.right + 1) cut.push("math box past the column");
}
return {
  spans: spans.length,
  typeset: spans.filter(s => s.querySelector("mjx-container svg")).length,
  raw: ["\\\\[", "\\\\(", "\\\\]", "\\\\)"].filter(t => prose.innerText.includes(t)),
  images: imgs.length,
  broken: imgs.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.src),
  foreign: res.filter(r => !r.name.startsWith(origin) &&
                           ["script", "link", "css", "img", "other"].includes(r.initiatorType))
              .map(r => r.initiatorType + " " + r.name),
  cut: cut,
  pageWidth: document.documentElement.scrollWidth,
  windowWidth: window.innerWidth,
};
"""


def _serve(site: Path) -> http.server.ThreadingHTTPServer:
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    handler = functools.partial(Quiet, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def _browser() -> webdriver.Chrome:
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for arg in (
        "--headless=new",
        "--no-sandbox",  # CI runs as root
        "--disable-dev-shm-usage",
        "--window-size=1280,900",
        # offline: no host but the local server resolves
        "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1",
    ):
        options.add_argument(arg)
    service = Service(shutil.which("chromedriver") or "/usr/bin/chromedriver")
    return webdriver.Chrome(options=options, service=service)


def check(site: Path) -> list[tuple[str, bool, str]]:
    """Each check as (name, passed, detail)."""
    server = _serve(site)
    driver = _browser()
    checks = []
    try:
        for page in PAGES:
            driver.get(f"http://127.0.0.1:{server.server_port}/{page}")
            WebDriverWait(driver, 60).until(
                lambda d: d.execute_script("return document.readyState") == "complete"
            )
            # the script may be missing (offline): then there is no startup to wait for
            driver.execute_script(
                "return window.MathJax && MathJax.startup ? MathJax.startup.promise : null"
            )
            r = driver.execute_script(REPORT)
            if page in MATH_PAGES:
                checks.append((f"{page}: math present", r["spans"] > 0, f"{r['spans']} spans"))
            if page in FIGURE_PAGES:
                checks.append((f"{page}: figures present", r["images"] > 0, f"{r['images']}"))
            checks += [
                (
                    f"{page}: math typeset",
                    r["typeset"] == r["spans"] and not r["raw"],
                    f"{r['typeset']} of {r['spans']} typeset; raw TeX left: {r['raw']}",
                ),
                (
                    f"{page}: images loaded",
                    not r["broken"],
                    f"{r['images']} images; broken {r['broken']}",
                ),
                (f"{page}: nothing from the network", not r["foreign"], str(r["foreign"])),
                (
                    f"{page}: nothing cut off at 1280 px",
                    not r["cut"] and r["pageWidth"] <= r["windowWidth"],
                    f"{r['cut']}; page {r['pageWidth']} px in {r['windowWidth']} px",
                ),
            ]
    finally:
        driver.quit()
        server.shutdown()
    return checks


def main(argv: list[str]) -> int:
    site = Path(argv[0] if argv else "site")
    if not (site / "index.html").exists():
        print(f"no built site at {site} (run mkdocs build first)")
        return 1
    checks = check(site)
    for name, ok, detail in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {name}  ({detail})")
    failed = sum(not ok for _, ok, _ in checks)
    print(f"{len(checks) - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
