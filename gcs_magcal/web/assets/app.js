// gcs-magcal coach page: follows the session over a WebSocket, draws it, speaks it.
// No library, no network but the ground station that served this page.
(function () {
  "use strict";
  var query = location.search.indexOf("token=") >= 0 ? location.search : "";
  var $ = function (id) { return document.getElementById(id); };
  var cells = null;          // the 320 display cells' unit vectors (body frame)
  var discMaps = {};         // canvas size + sign -> per-pixel cell index
  var lastDoc = null;
  var lastSpoken = 0;        // the newest utterance id said (or skipped)
  var muted = true;          // sound starts off: browsers speak only after a tap
  var backoff = 500;
  var socket = null;

  // ---------------------------------------------------------------- speech
  function speak(text) {
    if (!("speechSynthesis" in window)) return;
    window.speechSynthesis.cancel();          // the newest words matter more
    var u = new SpeechSynthesisUtterance(text);
    u.rate = 1.0;
    u.lang = "en";
    // a voice of the phone itself: some browsers' default voices are online services
    var voices = window.speechSynthesis.getVoices().filter(function (v) { return v.localService && /^en/i.test(v.lang); });
    if (voices.length) u.voice = voices[0];
    window.speechSynthesis.speak(u);
  }
  $("sound").addEventListener("click", function () {
    muted = !muted;
    $("sound").setAttribute("aria-pressed", muted ? "false" : "true");
    $("sound").textContent = muted ? "sound off: tap" : "sound on";
    if (muted) { if ("speechSynthesis" in window) window.speechSynthesis.cancel(); }
    else if (lastDoc) speak(lastDoc.speech ? lastDoc.speech.text : lastDoc.instruction);
  });
  if (!("speechSynthesis" in window)) $("sound").textContent = "no speech here";

  function maybeSpeak(doc) {
    var s = doc.speech;
    if (!s || s.id <= lastSpoken) return;
    lastSpoken = s.id;
    if (!muted && s.age_s < 6) speak(s.text);  // a page that catches up does not say old news
  }

  // ---------------------------------------------------------------- coverage discs
  // Seen from above the vehicle, as on the terminal: up = nose (+x), right = right side (+y);
  // "belly" holds the field directions with body z > 0, "top" those with z < 0.
  function discMap(size, sign) {
    var key = size + ":" + sign;
    if (discMaps[key]) return discMaps[key];
    var map = new Int16Array(size * size);
    for (var r = 0; r < size; r++) {
      var x = 1 - 2 * (r + 0.5) / size;
      for (var c = 0; c < size; c++) {
        var y = 2 * (c + 0.5) / size - 1, rr = x * x + y * y;
        if (rr > 1) { map[r * size + c] = -1; continue; }
        var z = sign * Math.sqrt(1 - rr), best = -2, bi = 0;
        for (var i = 0; i < cells.length; i++) {
          var d = cells[i][0] * x + cells[i][1] * y + cells[i][2] * z;
          if (d > best) { best = d; bi = i; }
        }
        map[r * size + c] = bi;
      }
    }
    return (discMaps[key] = map);
  }
  var LIT = [10, 125, 34], SECTION = [150, 215, 160], EMPTY = [215, 215, 215];
  function drawDisc(canvas, c, sign) {
    if (!cells) return;
    var size = canvas.width, ctx = canvas.getContext("2d"), map = discMap(size, sign);
    var img = ctx.createImageData(size, size), px = img.data;
    for (var p = 0; p < map.length; p++) {
      var cell = map[p];
      if (cell < 0) continue;
      var col = c.display_mask.charAt(cell) === "1" ? LIT : c.mask.charAt(cell >> 2) === "1" ? SECTION : EMPTY;
      px[4 * p] = col[0]; px[4 * p + 1] = col[1]; px[4 * p + 2] = col[2]; px[4 * p + 3] = 255;
    }
    ctx.putImageData(img, 0, 0);
    ctx.lineWidth = 2; ctx.strokeStyle = "#000";
    ctx.beginPath(); ctx.arc(size / 2, size / 2, size / 2 - 1, 0, 2 * Math.PI); ctx.stroke();
    var t = c.target_direction;
    if (t && (t[2] >= 0 ? 1 : -1) === sign) {       // where the coach is sending the pilot
      var tx = (t[1] + 1) / 2 * size, ty = (1 - t[0]) / 2 * size, s = size * 0.09;
      ctx.beginPath(); ctx.moveTo(tx, ty - s); ctx.lineTo(tx + s, ty); ctx.lineTo(tx, ty + s); ctx.lineTo(tx - s, ty);
      ctx.closePath(); ctx.fillStyle = "#ffd400"; ctx.fill(); ctx.lineWidth = 3; ctx.stroke();
    }
  }

  // ---------------------------------------------------------------- pictogram of the turn
  function qmul(a, b) {
    return [a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3], a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1], a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]];
  }
    function rotate(q, v) {  // body -> NED
    var p = qmul(qmul(q, [0, v[0], v[1], v[2]]), [q[0], -q[1], -q[2], -q[3]]);
    return [p[1], p[2], p[3]];
  }
  function levelled(q) {
    // the attitude with the heading taken out, from where gravity falls in the body (as the
    // instruction's words are): g = Rᵀ·down = [−sin θ, sin φ cos θ, cos φ cos θ] at zero yaw
    var g = rotate([q[0], -q[1], -q[2], -q[3]], [0, 0, 1]);
    var pitch = Math.asin(Math.max(-1, Math.min(1, -g[0]))), roll = Math.atan2(g[1], g[2]);
    var qr = [Math.cos(roll / 2), Math.sin(roll / 2), 0, 0], qp = [Math.cos(pitch / 2), 0, Math.sin(pitch / 2), 0];
    return qmul(qp, qr);
  }
  // The camera looks at the vehicle from behind, a little to its right and above (NED axes);
  // nearly straight behind and well above, so a vehicle upside down shows its belly
  var AZ = 0.2, EL = 0.8;
  var VIEW = [Math.cos(EL) * Math.cos(AZ), -Math.cos(EL) * Math.sin(AZ), Math.sin(EL)];  // toward the vehicle
  var RIGHT = (function () { var r = [-VIEW[1], VIEW[0], 0], n = Math.hypot(r[0], r[1]); return [r[0] / n, r[1] / n, 0]; })();
  var DOWN = [VIEW[1] * RIGHT[2] - VIEW[2] * RIGHT[1], VIEW[2] * RIGHT[0] - VIEW[0] * RIGHT[2],
              VIEW[0] * RIGHT[1] - VIEW[1] * RIGHT[0]];
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function project(w, cx, cy, s) { return [cx + s * dot(w, RIGHT), cy + s * dot(w, DOWN)]; }
  // a flat box: top blue, belly orange, right side green, left red; the nose (+x) has an arrow and a mast
  var L = 0.55, W = 0.38, T = 0.12;
  var FACES = [  // [outward normal (body), corners (body), colour]
    [[0, 0, -1], [[L, W, -T], [L, -W, -T], [-L, -W, -T], [-L, W, -T]], "#1f5fd1"],
    [[0, 0, 1], [[L, W, T], [-L, W, T], [-L, -W, T], [L, -W, T]], "#e07000"],
    [[1, 0, 0], [[L, W, T], [L, -W, T], [L, -W, -T], [L, W, -T]], "#999"],
    [[-1, 0, 0], [[-L, W, T], [-L, W, -T], [-L, -W, -T], [-L, -W, T]], "#bbb"],
    [[0, 1, 0], [[L, W, T], [L, W, -T], [-L, W, -T], [-L, W, T]], "#18a018"],   // right: green, as a
    [[0, -1, 0], [[L, -W, T], [-L, -W, T], [-L, -W, -T], [L, -W, -T]], "#d82020"]];  // left: red, nav light
  function path(ctx, points) {
    ctx.beginPath();
    points.forEach(function (p, i) { if (i) ctx.lineTo(p[0], p[1]); else ctx.moveTo(p[0], p[1]); });
    ctx.closePath();
  }
  function drawVehicle(ctx, q, cx, cy, s, faint) {
    var at = function (v) { return project(rotate(q, v), cx, cy, s); };
    FACES.forEach(function (f, i) {
      var seen = dot(rotate(q, f[0]), VIEW) < 0;
      if (!seen && !faint) return;
      path(ctx, f[1].map(at));
      if (faint) { ctx.lineWidth = 2; ctx.strokeStyle = "rgba(0,0,0,0.25)"; ctx.stroke(); return; }
      ctx.fillStyle = f[2]; ctx.fill(); ctx.lineWidth = 3; ctx.strokeStyle = "#000"; ctx.stroke();
      if (i < 2) {  // the nose arrow on the top and on the belly
        var z = i === 0 ? -T : T;
        path(ctx, [[L * 0.9, 0, z], [L * 0.1, W * 0.6, z], [L * 0.25, 0, z], [L * 0.1, -W * 0.6, z]].map(at));
        ctx.fillStyle = "#fff"; ctx.fill();
      }
    });
    if (faint) return;
    var c0 = at([L, 0, 0]), nose = at([L + 0.35, 0, 0]);
    ctx.beginPath(); ctx.moveTo(c0[0], c0[1]); ctx.lineTo(nose[0], nose[1]); ctx.lineWidth = 5; ctx.stroke();
    ctx.beginPath(); ctx.arc(nose[0], nose[1], 6, 0, 2 * Math.PI); ctx.fillStyle = "#000"; ctx.fill();
    ctx.font = "bold 22px sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
    var lx = nose[0] + (nose[0] - c0[0]) * 0.9, ly = nose[1] + (nose[1] - c0[1]) * 0.9;
    ctx.lineWidth = 5; ctx.strokeStyle = "#fff"; ctx.strokeText("nose", lx, ly); ctx.fillText("nose", lx, ly);
  }
  function drawYaw(ctx, cx, cy, r, d) {  // a curved arrow for the change of heading
    var dir = d > 0 ? 1 : -1, a0 = -Math.PI / 2, a1 = a0 + dir * Math.min(Math.abs(d), 2.6);
    ctx.beginPath(); ctx.ellipse(cx, cy, r, r * 0.35, 0, dir > 0 ? a0 : a1, dir > 0 ? a1 : a0);
    ctx.lineWidth = 6; ctx.strokeStyle = "#000"; ctx.stroke();
    var hx = cx + r * Math.cos(a1), hy = cy + r * 0.35 * Math.sin(a1);
    ctx.beginPath(); ctx.moveTo(hx, hy - 11); ctx.lineTo(hx + dir * 16, hy); ctx.lineTo(hx, hy + 11); ctx.closePath();
    ctx.fillStyle = "#000"; ctx.fill();
  }
  function drawSymbol(ctx, w, h, kind) {
    ctx.lineWidth = 12; ctx.strokeStyle = kind === "refused" ? "#c00" : kind === "verified" ? "#0a7d22" : "#000";
    ctx.lineCap = "round"; ctx.beginPath();
    var cx = w / 2, cy = h / 2;
    if (kind === "verified") { ctx.moveTo(cx - 60, cy); ctx.lineTo(cx - 15, cy + 45); ctx.lineTo(cx + 70, cy - 55); }
    else if (kind === "refused") { ctx.moveTo(cx - 50, cy - 50); ctx.lineTo(cx + 50, cy + 50);
                                   ctx.moveTo(cx + 50, cy - 50); ctx.lineTo(cx - 50, cy + 50); }
    else if (kind === "hold") { ctx.moveTo(cx - 25, cy - 50); ctx.lineTo(cx - 25, cy + 50);
                                ctx.moveTo(cx + 25, cy - 50); ctx.lineTo(cx + 25, cy + 50); }
    else { ctx.arc(cx, cy, 60, 0.3, 2 * Math.PI - 0.3); }  // turn / fly around
    ctx.stroke();
    if (kind === "turn") { ctx.beginPath(); ctx.moveTo(cx + 57, cy - 35); ctx.lineTo(cx + 57, cy - 5);
                           ctx.lineTo(cx + 30, cy - 20); ctx.closePath(); ctx.fillStyle = "#000"; ctx.fill(); }
    ctx.lineCap = "butt";
  }
  function drawPictogram(doc) {
    var canvas = $("pictogram"), ctx = canvas.getContext("2d"), w = canvas.width, h = canvas.height;
    ctx.clearRect(0, 0, w, h);
    var adv = doc.advice, state = doc.state;
    if (state === "verified" || state === "refused") return drawSymbol(ctx, w, h, state);
    if (state !== "collecting" || !adv) return drawSymbol(ctx, w, h, state === "connecting" ? "turn" : "hold");
    if (adv.done) return drawSymbol(ctx, w, h, "hold");
    if (!adv.target_q) return drawSymbol(ctx, w, h, "turn");
    var now = doc.attitude_q, cx = w / 2, cy = h / 2 + 5;
    if (now) drawVehicle(ctx, levelled(now), cx, cy, 130, true);
    drawVehicle(ctx, levelled(adv.target_q), cx, cy, 130, false);
    var yaw = /yaw (left|right) (\d+)/.exec(adv.instruction);  // the turn the words ask for
    if (yaw) drawYaw(ctx, cx, cy, 150, (yaw[1] === "right" ? 1 : -1) * Number(yaw[2]) * Math.PI / 180);
  }

  // ---------------------------------------------------------------- the page
  function fmt(v, digits, unit) { return v === null || v === undefined ? "–" : v.toFixed(digits) + unit; }
  function compassCard(c) {
    var id = "compass-" + c.instance, card = $(id);
    if (!card) {
      card = document.createElement("div");
      card.className = "compass"; card.id = id;
      card.innerHTML = '<h2><span class="label"></span></h2><div class="discs">' +
        '<div class="disc"><canvas width="96" height="96" class="belly"></canvas>belly</div>' +
        '<div class="disc"><canvas width="96" height="96" class="top"></canvas>top</div></div>' +
        '<div class="figures"></div><div class="verdict"></div>';
      $("compasses").appendChild(card);
    }
    return card;
  }
  function render(doc) {
    lastDoc = doc;
    document.body.className = "state-" + doc.state;
    $("state").textContent = doc.state;
    $("instruction").textContent = doc.instruction;
    var m = Math.floor((doc.elapsed_s || 0) / 60), s = Math.floor((doc.elapsed_s || 0) % 60);
    $("clock").textContent = (m < 10 ? "0" : "") + m + ":" + (s < 10 ? "0" : "") + s;
    var live = doc.compasses.filter(function (c) { return !c.silent; });
    var progress = live.length ? live.reduce(function (a, c) { return a + c.progress; }, 0) / live.length : 0;
    if (doc.state !== "collecting" && doc.state !== "connecting") progress = 1;
    $("progress-bar").style.width = Math.round(progress * 100) + "%";
    $("progress").setAttribute("aria-valuenow", Math.round(progress * 100));
    $("now").textContent = doc.attitude && doc.state === "collecting" ? "now: " + doc.attitude : doc.message || "";
    var warnings = (doc.advice && doc.state === "collecting") ? doc.advice.warnings : [];
    var ul = $("warnings"); ul.innerHTML = "";
    warnings.forEach(function (w) { var li = document.createElement("li"); li.textContent = "⚠ " + w; ul.appendChild(li); });
    drawPictogram(doc);
    var results = {};
    doc.results.forEach(function (r) { results[r.instance] = r; });
    doc.compasses.forEach(function (c) {
      var card = compassCard(c);
      card.classList.toggle("done", !!c.done);
      card.querySelector(".label").textContent = c.label;
      drawDisc(card.querySelector("canvas.belly"), c, 1);
      drawDisc(card.querySelector("canvas.top"), c, -1);
      card.querySelector(".figures").textContent = c.silent ? "sends no readings: left out" :
        Math.round(c.progress * 100) + "% · " + c.sections_lit + "/80\nheading ±" + fmt(c.heading_error_deg, 2, "°");
      var r = results[c.instance], v = card.querySelector(".verdict");
      v.className = "verdict" + (r ? (r.accepted ? " accepted" : " refused") : "");
      v.textContent = r ? (r.accepted ? "accepted" : "refused: " + r.reasons.join("; ")) : "";
    });
    var box = $("result"), done = ["verified", "refused", "done", "review", "writing", "verifying"];
    box.hidden = done.indexOf(doc.state) < 0;
    var n = doc.results.filter(function (r) { return r.accepted; }).length;
    var summary = {verified: "verified: the calibration is written and good",
                   refused: "refused: nothing more is written", done: "done: nothing was written",
                   review: "answer at the ground station: write or not", writing: "writing the parameters…",
                   verifying: "verifying: hold still"}[doc.state] || "";
    box.innerHTML = "";
    box.appendChild(document.createTextNode(summary));
    var why = document.createElement("span"); why.className = "why";
    why.textContent = doc.results.length ? n + " of " + doc.results.length + " compasses accepted" +
      (doc.state === "refused" && doc.message ? " · " + doc.message : "") : doc.message || "";
    box.appendChild(why);
    $("stop").hidden = doc.state !== "collecting";
    maybeSpeak(doc);
    document.dispatchEvent(new CustomEvent("gcs-status", {detail: doc}));  // for tools: what was drawn
  }

  // ---------------------------------------------------------------- the connection
  function linkState(ok) { $("link").className = ok ? "" : "lost"; document.body.classList.toggle("lost", !ok); }
  function connect() {
    var url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws" + query;
    socket = new WebSocket(url);
    socket.onopen = function () { backoff = 500; linkState(true); };
    socket.onmessage = function (e) { render(JSON.parse(e.data)); };
    socket.onclose = function () {            // reconnect; the first message then is the newest state
      linkState(false);
      setTimeout(connect, backoff);
      backoff = Math.min(5000, backoff * 2);
    };
  }
  $("stop").addEventListener("click", function () {
    if (socket && socket.readyState === 1) socket.send(JSON.stringify({type: "stop"}));
    $("stop").textContent = "stopping…";
  });
  fetch("/cells" + query).then(function (r) { return r.json(); }).then(function (c) {
    cells = c;
    if (lastDoc) render(lastDoc);
  });
  fetch("/status" + query).then(function (r) { return r.json(); }).then(function (d) { if (!lastDoc) render(d); });
  connect();
})();
