// The view's settings panel: the session's gains, rates and limits, as
// inputs that send a settings patch.

import { el } from "./dom.js";

export const settings = {
  /** The gains as sliders with their values, the rotation as a switch,
   * the rate and real-time factor as numbers; each sends an `update` and
   * shows the server's error beside itself when refused. */
  buildSettings(d) {
    this.controls = {};
    const row = (label, input, key) => {
      const error = el("div", { class: "error" });
      this.controls[key] = { input, error };
      return el("div", { class: "setting", "data-setting": key }, el("label", {}, label, input), error);
    };
    const send = async (key, patch) => {
      const { error } = this.controls[key];
      error.textContent = "";
      try {
        await this.stream.send({ type: "update", patch });
      } catch (err) {
        error.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
      }
    };
    const rows = [];
    for (const [key, value] of Object.entries(d.gains)) {
      if (typeof value === "boolean") {
        const input = el("input", { type: "checkbox", checked: value, onchange: (e) => send(key, { gains: { [key]: e.target.checked } }) });
        rows.push(row(`${key} `, input, key));
        continue;
      }
      const max = Math.max(value * 4, 1e-3);
      const number = el("input", { type: "number", value, step: "any" });
      const slider = el("input", { type: "range", min: 0, max, step: max / 1000, value });
      slider.addEventListener("input", () => (number.value = slider.value));
      slider.addEventListener("change", () => send(key, { gains: { [key]: Number(slider.value) } }));
      number.addEventListener("change", () => send(key, { gains: { [key]: Number(number.value) } }));
      const both = el("span", { class: "row" }, slider, number);
      rows.push(row(`${key} `, both, key));
      this.controls[key].slider = slider;
      this.controls[key].number = number;
    }
    for (const key of ["rate_hz", "real_time_factor"]) {
      const input = el("input", { type: "number", step: "any", value: d.session[key], onchange: (e) => send(key, { [key]: Number(e.target.value) }) });
      rows.push(row(`${key} `, input, key));
      this.controls[key].number = input;
    }
    this.settings.replaceChildren(...rows);
    this.buildModels(d);
  },

  /** Settings changed by anyone: the controls follow. */
  settingsChanged(patch) {
    this.modelsChanged(patch);
    for (const [key, value] of Object.entries(patch.gains ?? {})) {
      const c = this.controls?.[key];
      if (!c || value === null) continue;
      if (typeof value === "boolean") c.input.checked = value;
      else {
        if (c.slider && value > Number(c.slider.max)) c.slider.max = value * 2;
        if (c.slider) c.slider.value = value;
        if (c.number && document.activeElement !== c.number) c.number.value = value;
      }
    }
    for (const key of ["rate_hz", "real_time_factor"]) {
      const c = this.controls?.[key];
      if (c && patch[key] !== undefined && patch[key] !== null && document.activeElement !== c.number) c.number.value = patch[key];
    }
  },
};
