// The REST API of the labeling service, with the signed-in token. Shared by both pages.
"use strict";

const Api = {
  tokenKey: "cbrlhf.token",
  token() { return localStorage.getItem(this.tokenKey); },
  setToken(t) { t ? localStorage.setItem(this.tokenKey, t) : localStorage.removeItem(this.tokenKey); },

  async call(method, path, body) {
    const headers = { "Authorization": "Bearer " + (this.token() || "") };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let response;
    try {
      response = await fetch("/api/v1" + path, {
        method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (err) {
      const e = new Error("The labeling service cannot be reached (network down?).");
      e.network = true;
      throw e;
    }
    if (response.status === 204) return null;
    const data = await response.json().catch(() => ({}));
    if (!response.ok) {
      const e = new Error(typeof data.detail === "string" ? data.detail : response.statusText);
      e.status = response.status;
      throw e;
    }
    return data;
  },

  async download(path, filename) {
    const response = await fetch("/api/v1" + path, {
      headers: { "Authorization": "Bearer " + (this.token() || "") } });
    if (!response.ok) throw new Error("download failed: " + response.status);
    const url = URL.createObjectURL(await response.blob());
    const a = Object.assign(document.createElement("a"), { href: url, download: filename });
    document.body.appendChild(a);
    a.click();
    a.remove();
    URL.revokeObjectURL(url);
  },
};
