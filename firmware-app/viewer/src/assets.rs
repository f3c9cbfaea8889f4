//! The page and its libraries, embedded in the binary: nothing to install, works offline.
//!
//! three.js (MIT, `web/vendor/three/LICENSE`) is copied byte for byte from the npm package
//! pinned in `web/package-lock.json` by `scripts/vendor-viewer.sh`; the test suite checks the
//! copies against the package.

/// One file the viewer serves.
pub(crate) struct Asset {
    /// Its path under the server's root.
    pub path: &'static str,
    /// `Content-Type`.
    pub mime: &'static str,
    /// The bytes.
    pub body: &'static [u8],
}

const JS: &str = "text/javascript; charset=utf-8";

/// Every file, the page first.
pub(crate) const ASSETS: &[Asset] = &[
    Asset { path: "/", mime: "text/html; charset=utf-8", body: include_bytes!("../web/index.html") },
    Asset { path: "/viewer.js", mime: JS, body: include_bytes!("../web/viewer.js") },
    Asset {
        path: "/vendor/three/build/three.module.js",
        mime: JS,
        body: include_bytes!("../web/vendor/three/build/three.module.js"),
    },
    Asset {
        path: "/vendor/three/build/three.core.js",
        mime: JS,
        body: include_bytes!("../web/vendor/three/build/three.core.js"),
    },
    Asset {
        path: "/vendor/three/controls/OrbitControls.js",
        mime: JS,
        body: include_bytes!("../web/vendor/three/controls/OrbitControls.js"),
    },
    Asset {
        path: "/vendor/three/loaders/GLTFLoader.js",
        mime: JS,
        body: include_bytes!("../web/vendor/three/loaders/GLTFLoader.js"),
    },
    Asset {
        path: "/vendor/three/utils/BufferGeometryUtils.js",
        mime: JS,
        body: include_bytes!("../web/vendor/three/utils/BufferGeometryUtils.js"),
    },
    Asset {
        path: "/vendor/three/utils/SkeletonUtils.js",
        mime: JS,
        body: include_bytes!("../web/vendor/three/utils/SkeletonUtils.js"),
    },
    Asset {
        path: "/vendor/three/LICENSE",
        mime: "text/plain; charset=utf-8",
        body: include_bytes!("../web/vendor/three/LICENSE"),
    },
];

/// The file at `path`, if the viewer has it.
pub(crate) fn find(path: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.path == path || (a.path == "/" && path == "/index.html"))
}
