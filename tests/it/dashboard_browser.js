// Drives `kfml dashboard` in headless chromium with playwright-core (run by tests/it/dashboard.rs).
//
// Environment: KFML_DASHBOARD_URL (the page), KFML_STREAMS (rows to wait for), KFML_STREAM (the
// stream whose view is opened), KFML_SCREENSHOTS (a directory), KFML_PLAYWRIGHT (the
// playwright-core package directory; else `require('playwright-core')`), KFML_CHROMIUM (default
// /usr/bin/chromium).
//
// Prints JSON lines on stdout: {"ready"} once the page is loaded (the test then starts the
// publisher), {"rows"} when every row is there, and last {"done", ...} with what the test
// asserts: the wall time at which each row first showed a fault, the stream view's plotted data,
// the rows the filter left, and the page's console errors.
'use strict';
const fs = require('fs');
const os = require('os');
const path = require('path');

const { chromium } = require(process.env.KFML_PLAYWRIGHT || 'playwright-core');

const url = process.env.KFML_DASHBOARD_URL;
const streams = Number(process.env.KFML_STREAMS || '20');
const stream = process.env.KFML_STREAM || 'robot-1';
const shots = process.env.KFML_SCREENSHOTS || '.';
const say = (o) => process.stdout.write(JSON.stringify(o) + '\n');
const errors = [];

(async () => {
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'kfml-chromium-'));
  const context = await chromium.launchPersistentContext(profile, {
    executablePath: process.env.KFML_CHROMIUM || '/usr/bin/chromium',
    headless: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
    viewport: { width: 1180, height: 760 },
  });
  try {
    const page = context.pages()[0] || (await context.newPage());
    page.on('console', (m) => { if (m.type() === 'error') errors.push(m.text()); });
    page.on('pageerror', (e) => errors.push(String(e)));
    await page.goto(url);
    // Record, in the page, when each row first shows a fault (its data-fault attribute).
    await page.evaluate(() => {
      window.__faultSeen = {};
      const seen = (tr) => {
        if (tr.dataset && tr.dataset.fault && tr.dataset.fault !== 'none' && !(tr.dataset.stream in window.__faultSeen)) {
          window.__faultSeen[tr.dataset.stream] = Date.now();
        }
      };
      new MutationObserver((muts) => {
        for (const m of muts) {
          if (m.type === 'attributes') seen(m.target);
          for (const n of m.addedNodes || []) seen(n);
        }
      }).observe(document.querySelector('#fleet tbody'), { attributes: true, attributeFilter: ['data-fault'], childList: true, subtree: true });
      document.querySelectorAll('#fleet tbody tr').forEach(seen);
    });
    say({ event: 'ready' });

    await page.waitForFunction((n) => document.querySelectorAll('#fleet tbody tr').length >= n, streams, { timeout: 30000 });
    const rows = await page.$$eval('#fleet tbody tr', (trs) => trs.map((tr) => tr.dataset.stream));
    say({ event: 'rows', n: rows.length, wall: Date.now() });
    await page.screenshot({ path: path.join(shots, 'fleet-healthy.png') });

    await page.waitForFunction((n) => Object.keys(window.__faultSeen).length >= n, streams, { timeout: 60000, polling: 100 });
    const faultSeen = await page.evaluate(() => window.__faultSeen);
    // Faulty rows sort first; the fleet as it looks with every robot faulty.
    await page.waitForTimeout(600);
    await page.screenshot({ path: path.join(shots, 'fleet.png') });

    await page.fill('#filter', stream + ' ');
    await page.waitForTimeout(100);
    const filtered = await page.$$eval('#fleet tbody tr', (trs) => trs.filter((tr) => !tr.hidden).map((tr) => tr.dataset.stream));
    await page.fill('#filter', '');

    await page.click(`#fleet tbody tr[data-stream="${stream}"] td.params`);
    await page.waitForFunction((id) => window.kfmlPlot && window.kfmlPlot.stream === id && window.kfmlPlot.t.length >= 50, stream, { timeout: 20000 });
    await page.selectOption('#window', '300');
    await page.waitForTimeout(1500);
    const plot = await page.evaluate(() => window.kfmlPlot);
    const canvases = await page.$$eval('#plots canvas', (cs) => cs.length);
    const events = await page.$$eval('#events tbody tr', (trs) => trs.map((tr) => [...tr.cells].map((c) => c.textContent)));
    await page.selectOption('#window', '60');
    await page.waitForTimeout(300);
    await page.screenshot({ path: path.join(shots, 'stream.png'), fullPage: true });
    await page.goto('about:blank');
    say({ event: 'done', rows, faultSeen, filtered, plot, canvases, events, errors });
  } finally {
    await context.close();
    fs.rmSync(profile, { recursive: true, force: true });
  }
})().catch((e) => {
  say({ event: 'failed', error: String(e && e.stack || e), errors });
  process.exit(1);
});
