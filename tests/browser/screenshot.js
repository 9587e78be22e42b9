// Open the Rerun web viewer in Debian's headless Chromium and save screenshots.
// Usage: node screenshot.js URL OUT.png WAIT_MS [SHOTS] [EVERY_MS]
// With SHOTS > 1 the screenshots are OUT-0.png, OUT-1.png, ... EVERY_MS apart; "shot I" is
// printed once each is written (the caller may stop the browser once it has what it needs).
const { chromium } = require("playwright-core");
const t0 = Date.now();
const at = () => ((Date.now() - t0) / 1000).toFixed(1);

(async () => {
  const [url, out, waitMs, shots, everyMs] = process.argv.slice(2);
  const browser = await chromium.launch({
    executablePath: "/usr/bin/chromium",
    args: [
      "--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
      "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader",
      "--use-angle=swiftshader",
    ],
  });
  const page = await browser.newPage({ viewport: { width: 1400, height: 900 } });
  // what went wrong in the page, one line each for the caller: a failed request (the
  // viewer's stream from its server broken), an error in its console
  page.on("requestfailed", (req) =>
    console.log(`requestfailed ${at()} ${req.url()} ${req.failure()?.errorText ?? ""}`));
  page.on("console", (msg) => {
    if (msg.type() === "error") console.log(`console-error ${at()} ${msg.text().replace(/\s+/g, " ")}`);
  });
  page.on("pageerror", (err) => console.log(`pageerror ${at()} ${String(err).replace(/\s+/g, " ")}`));
  await page.goto(url, { waitUntil: "load", timeout: 60000 });
  // the viewer's wasm bundle takes 5-40 s to start on a loaded 2-core machine: wait for it
  // (up to 90 s), then WAIT_MS for the live data to arrive and render
  await page.waitForFunction(
    () => !document.body.innerText.includes("Loading Application Bundle"),
    null, { timeout: 90000, polling: 500 },
  ).catch(() => {});
  await page.waitForTimeout(Number(waitMs || 15000));
  const n = Number(shots || 1);
  for (let i = 0; i < n; i++) {
    if (i > 0) await page.waitForTimeout(Number(everyMs || 5000));
    await page.screenshot({ path: n > 1 ? out.replace(/\.png$/, `-${i}.png`) : out });
    console.log(`shot ${i}`);
    console.error(`shot ${i} at ${at()} s`);
  }
  await browser.close();
})().catch((err) => {
  console.error(err);
  process.exit(1);
});
