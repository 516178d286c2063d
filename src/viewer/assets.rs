//! The page, embedded in the binary so `omnisplat view` needs no Node and
//! no files at run time. `assets/viewer.js` is built from `web/` (see
//! `web/build.mjs`: `cd src/viewer/web && npm ci && npm run build`);
//! `assets/index.html` is written by hand.

/// One bundled file and the URL it is served at.
#[derive(Debug, Clone, Copy)]
pub struct Asset {
    pub url: &'static str,
    pub content_type: &'static str,
    pub bytes: &'static [u8],
}

const INDEX: &[u8] = include_bytes!("assets/index.html");

/// The licences of the packages inside `viewer.js`, one after another.
const LICENSES: &str = concat!(
    "omnisplat view bundles these packages in /viewer.js.\n\n",
    "== three.js (npm: three) ==\n",
    include_str!("assets/licenses/three.LICENSE.txt"),
    "\n== Spark (npm: @sparkjsdev/spark) ==\n",
    include_str!("assets/licenses/spark.LICENSE.txt"),
    "\n== fflate (npm: fflate; bundled inside Spark) ==\n",
    include_str!("assets/licenses/fflate.LICENSE.txt"),
);

pub const ASSETS: &[Asset] = &[
    Asset {
        url: "/",
        content_type: "text/html; charset=utf-8",
        bytes: INDEX,
    },
    Asset {
        url: "/index.html",
        content_type: "text/html; charset=utf-8",
        bytes: INDEX,
    },
    Asset {
        url: "/viewer.js",
        content_type: "text/javascript; charset=utf-8",
        bytes: include_bytes!("assets/viewer.js"),
    },
    Asset {
        url: "/licenses.txt",
        content_type: "text/plain; charset=utf-8",
        bytes: LICENSES.as_bytes(),
    },
];

/// The asset at exactly `url`.
pub fn find(url: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.url == url)
}
