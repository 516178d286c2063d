// Rebuilds the vendored page assets of `omnisplat view` (../assets):
//
//   cd src/viewer/web && npm ci && npm run build
//
// One minified ES module (viewer.js: main.js, three.js and Spark), no
// source map, and the licence of every package inside it. The Rust side
// embeds ../assets with include_bytes!, so nothing here is needed at run
// time. fflate is a devDependency only for its LICENSE: Spark's dist
// already contains fflate's code (it is bundled there, not imported).
import { build } from "esbuild";
import { copyFileSync, mkdirSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const here = dirname(fileURLToPath(import.meta.url));
const assets = join(here, "..", "assets");
mkdirSync(join(assets, "licenses"), { recursive: true });

await build({
  entryPoints: [join(here, "main.js")],
  bundle: true,
  minify: true,
  format: "esm",
  target: "es2022",
  sourcemap: false,
  // Keep the upstream licence banners (the @license / /*! comments) in one
  // block at the end of the bundle.
  legalComments: "eof",
  outfile: join(assets, "viewer.js"),
  logLevel: "info",
});

for (const [pkg, name] of [
  ["three", "three.LICENSE.txt"],
  ["@sparkjsdev/spark", "spark.LICENSE.txt"],
  ["fflate", "fflate.LICENSE.txt"],
]) {
  copyFileSync(join(here, "node_modules", pkg, "LICENSE"), join(assets, "licenses", name));
}
