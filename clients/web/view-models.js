// The view's models panel: the imperfect links, sensors and wheels as
// switches and sliders, and a vehicle failed or recovered. A model is sent
// whole (a PATCH replaces it), built from what the session has now with
// the one value changed; `null` turns it off.

import { el } from "./dom.js";

/** What a model is when its switch turns it on. */
const FRESH = {
  comm: { loss: { model: "bernoulli", p: 0.3 }, delay_steps: 0 },
  sensing: { obstacle_sigma: 0.1, neighbour_sigma: 0, miss: 0 },
  actuation: { wheel_base: 0.5, max_wheel_speed: 1.5, lag: 0 },
};

/** The sliders: model, the field's path in it, label, range, step. */
const SLIDERS = [
  ["comm", ["loss", "p"], "loss p", 0, 1, 0.01],
  ["comm", ["delay_steps"], "delay, steps", 0, 20, 1],
  ["comm", ["range"], "range", 0, 100, 0.5],
  ["sensing", ["obstacle_sigma"], "obstacle σ", 0, 1, 0.01],
  ["sensing", ["neighbour_sigma"], "neighbour σ", 0, 1, 0.01],
  ["sensing", ["miss"], "miss", 0, 1, 0.01],
  ["actuation", ["max_wheel_speed"], "max wheel speed", 0.05, 5, 0.05],
  ["actuation", ["lag"], "wheel lag, s", 0, 2, 0.01],
];

const LABELS = { comm: "links lose and lag", sensing: "sensors err", actuation: "wheels saturate and lag" };

/** A slider's value in a model: a delay range shows its max, a burst
 * model its mean loss; a missing range is the slider's top (no limit). */
function read(model, path, max) {
  if (!model) return null;
  if (path[0] === "loss") {
    const l = model.loss;
    if (!l) return 0;
    if (l.model === "bernoulli") return l.p;
    return (l.p_bg * l.loss_good + l.p_gb * l.loss_bad) / Math.max(1e-12, l.p_gb + l.p_bg);
  }
  const v = model[path[0]];
  if (path[0] === "delay_steps") return typeof v === "object" && v ? v.max : (v ?? 0);
  if (path[0] === "range" || path[0] === "max_wheel_speed") return v ?? max;
  return v ?? 0;
}

/** `model` with the slider's field set to `value`. */
function write(model, path, value, max) {
  const m = { ...model };
  if (path[0] === "loss") m.loss = { model: "bernoulli", p: value };
  else if ((path[0] === "range" || path[0] === "max_wheel_speed") && value >= max) delete m[path[0]];
  else m[path[0]] = value;
  return m;
}

export const models = {
  /** The switches, sliders and the failure row, under the settings. */
  buildModels(d) {
    this.models = { comm: d.models?.comm ?? null, sensing: d.models?.sensing ?? null, actuation: d.models?.actuation ?? null };
    this.modelControls = [];
    const error = el("div", { class: "error model-error" });
    const send = async (patch) => {
      error.textContent = "";
      try {
        await this.stream.send({ type: "update", patch });
      } catch (err) {
        error.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
      }
    };
    const rows = [el("h4", {}, "Beyond the paper")];
    for (const key of ["comm", "sensing", "actuation"]) {
      const toggle = el("input", {
        type: "checkbox",
        class: `model-${key}`,
        onchange: (e) => send({ [key]: e.target.checked ? (this.models[key] ?? FRESH[key]) : null }),
      });
      rows.push(el("div", { class: "setting" }, el("label", {}, `${LABELS[key]} `, toggle)));
      this.modelControls.push({ key, toggle });
      for (const [model, path, label, min, max, step] of SLIDERS.filter((s) => s[0] === key)) {
        const number = el("span", { class: "muted value" });
        const slider = el("input", { type: "range", class: `model-${key}-${path.join("-")}`, min, max, step });
        slider.addEventListener("input", () => (number.textContent = slider.value));
        slider.addEventListener("change", () => {
          const now = this.models[model] ?? FRESH[model];
          send({ [model]: write(now, path, Number(slider.value), max) });
        });
        rows.push(el("div", { class: "setting model-slider" }, el("label", {}, `${label} `, el("span", { class: "row" }, slider, number))));
        this.modelControls.push({ key, path, slider, number, max });
      }
    }
    // A vehicle fails, or recovers, from the next step on.
    const vehicle = el("input", { type: "number", class: "failure-vehicle", min: 0, step: 1, value: 0 });
    const kind = el("select", { class: "failure-kind" }, ...["stop", "drift", "silent", "recover"].map((k) => el("option", { value: k }, k)));
    const fail = el("button", {
      class: "failure-apply",
      onclick: async () => {
        error.textContent = "";
        try {
          await this.stream.send({ type: "set_failure", vehicle: Number(vehicle.value), failure: kind.value === "recover" ? null : kind.value });
        } catch (err) {
          error.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
        }
      },
    }, "apply");
    rows.push(el("div", { class: "setting" }, el("label", {}, "vehicle ", el("span", { class: "row" }, vehicle, kind, fail))));
    rows.push(error);
    this.settings.append(...rows);
    this.showModels();
  },

  /** The controls show the models as they are. */
  showModels() {
    for (const c of this.modelControls ?? []) {
      const m = this.models[c.key];
      if (!c.slider) {
        c.toggle.checked = !!m;
        continue;
      }
      c.slider.disabled = !m;
      const v = read(m, c.path, c.max);
      if (v !== null) c.slider.value = v;
      c.number.textContent = m ? (v >= c.max && (c.path[0] === "range" || c.path[0] === "max_wheel_speed") ? "none" : String(+Number(v).toFixed(3))) : "off";
    }
  },

  /** A settings change (anyone's) with models in it. */
  modelsChanged(patch) {
    let changed = false;
    for (const key of ["comm", "sensing", "actuation"]) {
      if (key in patch) {
        this.models[key] = patch[key];
        changed = true;
      }
    }
    if (changed) this.showModels();
  },
};
