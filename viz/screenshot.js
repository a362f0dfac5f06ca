// Screenshot of the Rerun web viewer in headless Chromium (playwright-core).
// usage: node viz/screenshot.js URL OUT.png [WAIT_MS] [WIDTH] [HEIGHT] [GO_FILE]
// Run by viz/screenshot.py, which starts what serves the viewer.  With GO_FILE, the viewer stays open
// (receiving a live run) until that file exists, then WAIT_MS later the picture is taken.
const { chromium } = require("playwright-core");
(async () => {
  const [url, out, wait, width, height, go] = process.argv.slice(2);
  const fs = require("fs");
  const browser = await chromium.launch({
    executablePath: "/usr/bin/chromium",
    args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"],
  });
  try {
    const page = await browser.newPage({ viewport: { width: Number(width || 1600), height: Number(height || 1000) } });
    await page.goto(url);
    await page.waitForFunction(() => window._handle !== undefined, null, { timeout: 120000 });
    while (go && !fs.existsSync(go)) await page.waitForTimeout(200);
    await page.waitForTimeout(Number(wait || 20000));
    await page.screenshot({ path: out });
  } finally {
    await browser.close();
  }
})().catch((e) => { console.error(e); process.exit(1); });
