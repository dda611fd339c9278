"use strict";
// The upload form (/ui/) and the live progress of a job (/ui/jobs/{id}). No dependencies.

(function () {
  const form = document.getElementById("upload");
  if (form) setUpUpload(form);
  const status = document.getElementById("status");
  if (status && status.dataset.terminal !== "yes") pollJob(status);
  const evalStatus = document.getElementById("eval-status");
  if (evalStatus && evalStatus.dataset.terminal !== "yes") {
    setTimeout(() => location.reload(), 3000);
  }

  function optionsOf(f) {
    const opts = {};
    for (const key of ["views", "iterations", "splat_iterations", "top_k", "min_inliers"]) {
      const v = f.elements[key].value.trim();
      if (v !== "") opts[key] = parseInt(v, 10);
    }
    if (f.elements.preset.value) opts.preset = f.elements.preset.value;
    const prior = ["lat", "lon", "radius_m"].map((k) => f.elements["prior_" + k].value.trim());
    if (prior.some((v) => v !== "")) {
      if (prior.some((v) => v === "")) throw new Error("a prior needs lat, lon and radius");
      opts.prior = { lat: parseFloat(prior[0]), lon: parseFloat(prior[1]),
                     radius_m: parseFloat(prior[2]) };
    }
    return opts;
  }

  function setUpUpload(f) {
    const drop = document.getElementById("drop");
    const input = document.getElementById("file");
    const text = document.getElementById("drop-text");
    const err = document.getElementById("upload-error");
    const show = () => { if (input.files.length) text.textContent = input.files[0].name; };
    input.addEventListener("change", show);
    for (const ev of ["dragenter", "dragover"]) {
      drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.add("over"); });
    }
    for (const ev of ["dragleave", "drop"]) {
      drop.addEventListener(ev, () => drop.classList.remove("over"));
    }
    drop.addEventListener("drop", (e) => {
      e.preventDefault();
      if (e.dataTransfer.files.length) { input.files = e.dataTransfer.files; show(); }
    });
    f.addEventListener("submit", async (e) => {
      e.preventDefault();
      err.hidden = true;
      const button = document.getElementById("submit");
      try {
        if (!input.files.length) throw new Error("choose a zip first");
        const body = new FormData();
        body.append("file", input.files[0]);
        body.append("options", JSON.stringify(optionsOf(f)));
        button.disabled = true;
        const r = await fetch("/jobs", { method: "POST", body });
        const data = await r.json().catch(() => ({}));
        if (!r.ok) throw new Error(`${r.status}: ${typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail || data)}`);
        location.assign(`/ui/jobs/${data.id}`);
      } catch (x) {
        err.textContent = `Not submitted: ${x.message}`;
        err.hidden = false;
        button.disabled = false;
      }
    });
  }

  function pollJob(el) {
    const id = el.dataset.job;
    const terminal = ["succeeded", "failed", "cancelled"];
    const tick = async () => {
      // A hidden tab does not poll; it catches up when shown again.
      if (document.hidden) { document.addEventListener("visibilitychange", tick, { once: true }); return; }
      try {
        // /state is one row read: the page shows nothing of the events or the result here.
        const r = await fetch(`/jobs/${id}/state`, { headers: { Accept: "application/json" } });
        if (r.ok) {
          const job = await r.json();
          document.getElementById("state").textContent = job.state;
          document.getElementById("iteration").textContent = job.iteration ?? "–";
          document.getElementById("progress").value = job.progress;
          document.getElementById("percent").textContent = `${(100 * job.progress).toFixed(1)}%`;
          if (terminal.includes(job.state)) { location.reload(); return; }
        }
      } catch (x) { /* the server restarts: try again */ }
      setTimeout(tick, 1000);
    };
    setTimeout(tick, 500);
  }
})();
