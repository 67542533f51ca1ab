// Drives Foxglove Studio (served by rqd.sim.studio_shot) in Debian's headless Chromium with
// playwright-core: imports rqd's layout through the app's own "Import layout" button, checks
// that every panel of the layout is on screen with its title, and takes the screenshot.
// Usage: node shot.cjs URL LAYOUT.json OUT.png TITLES_JSON UNTIL
// (UNTIL [s of the UTC day, as the playback bar shows the log's time]: after loading, play up
// to that time and pause, so that the event log fills as it does live; "" to stay where the
// URL's time= put it)
// Prints one JSON line: {"ok": bool, "titles": [...], "missing": [...], "errors": [...]}.
const fs = require("fs");
const path = require("path");
const { chromium } = require("playwright-core");

const [url, layoutPath, out, titlesJson, untilArg] = process.argv.slice(2);
const titles = JSON.parse(titlesJson);
const FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  "--use-angle=swiftshader", "--enable-unsafe-swiftshader"];

async function main() {
  const errors = [];
  const browser = await chromium.launch({ executablePath: process.env.RQD_CHROMIUM || "/usr/bin/chromium",
    args: FLAGS, timeout: 30000 });
  try {
    const page = await browser.newPage({ viewport: { width: 1600, height: 900 } });
    page.setDefaultTimeout(90000);
    page.on("pageerror", (e) => errors.push(String(e).slice(0, 300)));
    // The app's import asks the File System Access API for a file; hand it rqd's layout.
    await page.addInitScript(([name, text]) => {
      window.showOpenFilePicker = async () => [{
        getFile: async () => new File([text], name, { type: "application/json" }) }];
    }, [path.basename(layoutPath), fs.readFileSync(layoutPath, "utf8")]);
    // the host page logs "App rendered" once the app is mounted (a 56 MB bundle: slow on a
    // loaded host)
    const rendered = page.waitForEvent("console", { predicate: (m) => m.text() === "App rendered",
      timeout: 180000 });
    rendered.catch(() => {});
    await page.goto(url, { timeout: 180000 });
    await rendered;
    await page.click('[data-sidebar-key="layouts"]');
    await page.click('[aria-label="Import layout"]');
    for (const t of titles) {
      await page.getByText(t, { exact: true }).first().waitFor({ state: "visible" }).catch(() => {});
    }
    await page.click('[data-sidebar-key="layouts"]');  // close the sidebar: the panels get the room
    // the 3D panel's first-use hint ("Open settings to ..."): dismiss it as a user would
    const hint = page.getByText("Open settings to configure topics and layers.");
    if (await hint.isVisible()) {
      await hint.locator("xpath=..").getByRole("button").first().click().catch(() => {});
    }
    // wait until the app's read-ahead under the playback bar (its loaded ranges) has stopped
    // growing, then give the plots (their own preload of the whole log) and the scene time
    const loaded = async () => page.evaluate(() => {
      const bars = [...document.querySelectorAll('[class*="ProgressPlot-range"]')];
      const track = bars[0]?.parentElement?.getBoundingClientRect().width ?? 0;
      return track > 0 ? bars.reduce((s, b) => s + b.getBoundingClientRect().width, 0) / track : 0;
    });
    const until = Date.now() + Number(process.env.RQD_STUDIO_PRELOAD_MS || 120000);
    let fraction = await loaded(), still = 0;
    while (still < 5 && Date.now() < until) {
      await page.waitForTimeout(1000);
      const now = await loaded();
      still = now > 0 && now === fraction ? still + 1 : 0;
      fraction = now;
    }
    if (still < 5) errors.push("the log was still loading at the deadline");
    await page.waitForTimeout(Number(process.env.RQD_STUDIO_SETTLE_MS || 8000));
    const timeBox = page.locator('[data-testid="PlaybackTime-text"] input');
    const shown = async () => {  // the playback bar's time, "12:00:03.420 AM GMT", in s of the day
      const m = /(\d+):(\d\d):(\d\d(?:\.\d+)?) (AM|PM)/.exec(await timeBox.inputValue());
      return m ? ((Number(m[1]) % 12) + (m[4] === "PM" ? 12 : 0)) * 3600 + Number(m[2]) * 60 + Number(m[3]) : NaN;
    };
    if (untilArg !== "") {
      const until = Number(untilArg), stop = Date.now() + 300000;
      await page.click('button[title="Play"]');
      while (!(await shown() >= until - 0.05) && Date.now() < stop) await page.waitForTimeout(100);
      await page.click('button[title="Pause"]');
      if (!(await shown() >= until - 0.05)) errors.push(`playback did not reach ${until} s in 300 s`);
      await page.waitForTimeout(3000);
    }
    const shownTime = await timeBox.inputValue().catch(() => "");
    const missing = [];
    for (const t of titles) {
      if (!(await page.getByText(t, { exact: true }).first().isVisible())) missing.push(t);
    }
    await page.screenshot({ path: out });
    console.log(JSON.stringify({ ok: missing.length === 0 && errors.length === 0, titles, missing, time: shownTime, errors }));
  } finally {
    await browser.close();
  }
}
main().catch((e) => { console.log(JSON.stringify({ ok: false, errors: [String(e).slice(0, 500)] })); process.exit(1); });
