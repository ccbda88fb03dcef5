// JSON merge patch (RFC 7386, section 2), what the event stream's `status-patch` events carry:
// services/panel/merge_patch.py builds them. A null removes a member; arrays come whole.
"use strict";

function mergePatch(target, patch) {
  if (patch === null || typeof patch !== "object" || Array.isArray(patch)) return patch;
  const out = target !== null && typeof target === "object" && !Array.isArray(target) ? { ...target } : {};
  for (const [k, v] of Object.entries(patch)) {
    if (v === null) delete out[k]; else out[k] = mergePatch(out[k], v);
  }
  return out;
}
