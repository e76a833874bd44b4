// How docs/images/viewer_ts3.png was made (docs/viewer.md, "The picture"): Rerun's web viewer in headless
// Chromium, drawn by its software renderer (SwiftShader), driven by playwright-core.
//
//   node viewer_screenshot.js URL OUT.png [WAIT_MS] [TIME]
//
// URL: the web viewer's address that `snakefly replay LOG_DIR --view` prints without a display. The page loads,
// waits WAIT_MS (default 35000: the viewer's wasm and the recording), then, with TIME (e.g. +15.5s), types it
// into the time panel's time field (at the bottom left of a 1600 x 1000 window), and takes the screenshot.
const { chromium } = require('playwright-core');

(async () => {
  const [url, out] = [process.argv[2], process.argv[3]];
  const waitMs = Number(process.argv[4] || 35000);
  const time = process.argv[5];
  const browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium', headless: true,
    args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist'],
  });
  const page = await browser.newPage({ viewport: { width: 1600, height: 1000 }, colorScheme: 'dark' });
  await page.goto(url, { waitUntil: 'load' });
  await page.waitForTimeout(waitMs);
  if (time !== undefined) {
    const row = 864; // the time panel's top row: play button at x 25, time field at x 415
    await page.mouse.click(25, row); // pause (the viewer follows the live stream until then)
    await page.waitForTimeout(1000);
    await page.mouse.dblclick(415, row);
    await page.keyboard.press('Control+A');
    await page.keyboard.type(time);
    await page.keyboard.press('Enter');
    await page.mouse.move(600, 400);
    await page.waitForTimeout(5000);
  }
  await page.screenshot({ path: out });
  await browser.close();
})();
