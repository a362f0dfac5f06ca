// Screenshot of the Rerun web viewer in headless Chromium (playwright-core).
// usage: node viz/screenshot.js URL OUT.png [WAIT_MS] [WIDTH] [HEIGHT]
// Run by viz/screenshot.py, which starts what serves the viewer.
const { chromium } = require("playwright-core");
(async () => {
  const [url, out, wait, width, height] = process.argv.slice(2);
  const browser = await chromium.launch({
    executablePath: "/usr/bin/chromium",
    args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"],
  });
  try {
    const page = await browser.newPage({ viewport: { width: Number(width || 1600), height: Number(height || 1000) } });
    await page.goto(url);
    await page.waitForFunction(() => window._handle !== undefined, null, { timeout: 120000 });
    await page.waitForTimeout(Number(wait || 20000));
    await page.screenshot({ path: out });
  } finally {
    await browser.close();
  }
})().catch((e) => { console.error(e); process.exit(1); });
