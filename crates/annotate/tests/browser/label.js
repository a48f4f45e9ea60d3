// Labels two maps in dfannotate's page with the mouse and the keyboard, in Debian's chromium
// (headless) driven by playwright-core; reloads; prints what the page then shows as JSON and
// writes a screenshot of the first map. Run by crates/annotate/tests/browser.rs.
//
//   node label.js URL SCREENSHOT.png
"use strict";
const { chromium } = require("playwright-core");

(async () => {
  const [url, shot] = process.argv.slice(2);
  const browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    args: ["--no-sandbox", "--disable-gpu"],
  });
  const page = await browser.newPage({ viewport: { width: 1200, height: 700 } });
  page.on("pageerror", (e) => { console.error("page error:", e.message); process.exitCode = 3; });
  const ready = (id) => page.waitForFunction(
    (want) => S.img && S.label && S.img.complete && (want === null || S.id === want), id);
  const saved = () => page.waitForFunction(() => !S.pending && document.querySelector("#status").textContent === "saved");
  await page.goto(url);
  await ready(null);
  await page.selectOption("#filter", "unlabelled");
  await page.waitForFunction(() => S.items.length && S.items.every((it) => it.state === "unlabelled"));
  await ready(await page.evaluate(() => S.items[0].id));
  const first = await page.evaluate(() => S.id);
  const bb = await (await page.$("#c")).boundingBox();
  const drag = async (x0, y0, x1, y1) => {
    await page.mouse.move(bb.x + x0, bb.y + y0);
    await page.mouse.down();
    await page.mouse.move(bb.x + x1, bb.y + y1, { steps: 6 });
    await page.mouse.up();
  };
  // Map 1: the right box first, then the left one; a third, and a fourth that is refused.
  await drag(400, 40, 600, 200);
  await drag(20, 50, 220, 250);
  await drag(250, 60, 350, 160);
  await drag(360, 250, 390, 300);
  const refused = await page.evaluate(() => document.querySelector("#status").textContent);
  // Select the middle box and delete it; select the left one and nudge it 10 px right.
  await page.mouse.click(bb.x + 300, bb.y + 110);
  await page.keyboard.press("Delete");
  await page.mouse.click(bb.x + 120, bb.y + 150);
  await page.keyboard.press("Shift+ArrowRight");
  // Undo the nudge, redo it; mark the map verified.
  await page.keyboard.press("Control+z");
  await page.keyboard.press("Control+Shift+z");
  await page.keyboard.press(" ");
  await saved();
  // Map 2: next, "no navigable space".
  await page.keyboard.press("d");
  const second = await page.evaluate(() => S.items[1].id);
  await ready(second);
  await page.keyboard.press("x");
  await saved();
  // Reload: what the server kept.
  await page.reload();
  await ready(null);
  const kept = {};
  for (const id of [first, second]) {
    await page.evaluate((want) => { const i = S.items.findIndex((it) => it.id === want); go(i); }, id);
    await ready(id);
    kept[id] = await page.evaluate(() => S.label);
    if (id === first) await (await page.$("#c")).screenshot({ path: shot });
  }
  console.log(JSON.stringify({ first, second, refused, kept }));
  await browser.close();
})().catch((e) => { console.error(e); process.exit(2); });
