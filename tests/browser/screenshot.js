// Open the Rerun web viewer in Debian's headless Chromium and save a screenshot.
// Usage: node screenshot.js URL OUT.png WAIT_MS
const { chromium } = require("playwright-core");

(async () => {
  const [url, out, waitMs] = process.argv.slice(2);
  const browser = await chromium.launch({
    executablePath: "/usr/bin/chromium",
    args: [
      "--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
      "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader",
      "--use-angle=swiftshader",
    ],
  });
  const page = await browser.newPage({ viewport: { width: 1400, height: 900 } });
  await page.goto(url, { waitUntil: "load", timeout: 60000 });
  // the viewer's wasm bundle takes 5-40 s to start on a loaded 2-core machine: wait for it
  // (up to 90 s), then WAIT_MS for the live data to arrive and render
  await page.waitForFunction(
    () => !document.body.innerText.includes("Loading Application Bundle"),
    null, { timeout: 90000, polling: 500 },
  ).catch(() => {});
  await page.waitForTimeout(Number(waitMs || 15000));
  await page.screenshot({ path: out });
  await browser.close();
})().catch((err) => {
  console.error(err);
  process.exit(1);
});
