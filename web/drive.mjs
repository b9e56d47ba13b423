// Open pages in Debian's chromium (headless, through playwright-core), wait until each page sets
// window.facelightDone, and print one JSON line: {"pages": [{url, result, console, screenshot}]}.
// Usage: node drive.mjs SPEC.json   SPEC = {"chromium": "/usr/bin/chromium", "timeout_ms": 30000,
//        "viewport": [w, h], "pages": [{"url": ..., "screenshot": "out.png" | null, "before": "js" | null}]}
// Called by facelight_torch/render/web.py (the engine test and `facelight view`); no network, no browser download.
import { readFileSync } from 'node:fs';
import { chromium } from 'playwright-core';

const spec = JSON.parse(readFileSync(process.argv[2], 'utf8'));
const userDataDir = spec.user_data_dir;
const args = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync',
  '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--autoplay-policy=no-user-gesture-required'];
const context = await chromium.launchPersistentContext(userDataDir, {
  executablePath: spec.chromium, headless: true, args,
  viewport: { width: spec.viewport?.[0] ?? 800, height: spec.viewport?.[1] ?? 600 },
});
const out = [];
try {
  for (const p of spec.pages) {
    const page = await context.newPage();
    const log = [];
    page.on('console', (m) => log.push(`${m.type()}: ${m.text()}`));
    page.on('pageerror', (e) => log.push(`pageerror: ${e.message}`));
    await page.goto(p.url);
    let result = null;
    let error = null;
    try {
      await page.waitForFunction(() => window.facelightDone === true, null, { timeout: spec.timeout_ms ?? 30000 });
      result = await page.evaluate(() => window.facelightResult ?? null);
    } catch (e) {
      error = String(e.message || e).split('\n')[0];
    }
    if (p.screenshot && !error) await page.screenshot({ path: p.screenshot });
    out.push({ url: p.url, result, error, console: log, screenshot: p.screenshot ?? null });
    await page.close();
  }
} finally {
  await context.close();
}
process.stdout.write(JSON.stringify({ pages: out }) + '\n');
