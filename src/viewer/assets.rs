//! The page, embedded in the binary so `omnisplat view` needs no Node and
//! no files at run time. `assets/viewer.js` is built from `web/` (see
//! `web/build.mjs`: `cd src/viewer/web && npm ci && npm run build`);
//! `assets/index.html` is written by hand.
//!
//! A model the page cannot show (a readable file that is not a 3DGS
//! splat) is named in the page itself, before any script runs
//! ([`index_with_model_error`]), so the message shows even where the
//! script or WebGL does not.

/// One bundled file and the URL it is served at.
#[derive(Debug, Clone, Copy)]
pub struct Asset {
    pub url: &'static str,
    pub content_type: &'static str,
    pub bytes: &'static [u8],
}

// As text (checked UTF-8 at compile time) so the model-error box can be
// filled in without a fallible conversion.
const INDEX_TEXT: &str = include_str!("assets/index.html");
pub const INDEX: &[u8] = INDEX_TEXT.as_bytes();
/// The page's content type.
pub const HTML: &str = "text/html; charset=utf-8";

/// The empty message box of `index.html` that [`index_with_model_error`]
/// fills (and unhides).
const MODEL_ERROR_SLOT: &str = r#"<div id="model-error" hidden></div>"#;

/// `index.html` with `message` in its model-error box, HTML-escaped: the
/// message quotes a file name and, for a broken header, the file's own
/// text, neither of which may become markup.
pub fn index_with_model_error(message: &str) -> Vec<u8> {
    let filled = format!(
        r#"<div id="model-error" role="alert">{}</div>"#,
        crate::report::html::escape(message)
    );
    INDEX_TEXT
        .replacen(MODEL_ERROR_SLOT, &filled, 1)
        .into_bytes()
}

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
        content_type: HTML,
        bytes: INDEX,
    },
    Asset {
        url: "/index.html",
        content_type: HTML,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_has_one_model_error_slot_and_fills_it_escaped() {
        let page = INDEX_TEXT;
        assert_eq!(page.matches(MODEL_ERROR_SLOT).count(), 1);
        let filled =
            String::from_utf8(index_with_model_error("a <b>&\"c\" is not a 3DGS splat")).unwrap();
        assert!(!filled.contains(MODEL_ERROR_SLOT));
        assert!(
            filled.contains("a &lt;b&gt;&amp;&quot;c&quot; is not a 3DGS splat"),
            "{filled}"
        );
        assert!(!filled.contains("<b>"));
        // The rest of the page is unchanged.
        assert_eq!(
            filled.replace(
                r#"<div id="model-error" role="alert">a &lt;b&gt;&amp;&quot;c&quot; is not a 3DGS splat</div>"#,
                MODEL_ERROR_SLOT
            ),
            page
        );
    }
}
