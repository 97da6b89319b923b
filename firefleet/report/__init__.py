"""`report.html`: one self-contained page per demo, train or eval run (plots embedded as PNG
data URIs, nothing fetched). `html` builds the page, `plots` and `firemap` draw, `runs`
composes each command's report; the per-round data comes from `sim.timeline`."""
