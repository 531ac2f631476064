// omp-bench results site: draws the Plotly figures whose JSON sits beside their <div>, and sorts tables by a
// clicked header (numbers by their leading value, "-" last), with no other script than plotly.min.js.
"use strict";

function drawPlots() {
  for (const node of document.querySelectorAll("script.plot-data")) {
    const fig = JSON.parse(node.textContent);
    const target = document.getElementById(node.dataset.target);
    Plotly.newPlot(target, fig.data, fig.layout, {responsive: true, displaylogo: false});
  }
}

function sortKey(text) {
  const t = text.trim();
  const m = t.match(/^[-+]?\d+(\.\d+)?/);
  if (m && t !== "-") return {num: parseFloat(m[0])};
  return {str: t === "-" ? null : t.toLowerCase()};
}

function compare(a, b) {
  if (a.num !== undefined && b.num !== undefined) return a.num - b.num;
  if (a.num !== undefined) return -1;
  if (b.num !== undefined) return 1;
  if (a.str === null) return b.str === null ? 0 : 1;
  if (b.str === null) return -1;
  return a.str < b.str ? -1 : a.str > b.str ? 1 : 0;
}

function makeSortable(table) {
  const heads = table.tHead.rows[0].cells;
  for (let i = 0; i < heads.length; i++) {
    heads[i].addEventListener("click", () => {
      const desc = heads[i].classList.contains("asc");
      for (const h of heads) h.classList.remove("asc", "desc");
      heads[i].classList.add(desc ? "desc" : "asc");
      const body = table.tBodies[0];
      const rows = Array.from(body.rows);
      rows.sort((r, s) => {
        const order = compare(sortKey(r.cells[i].textContent), sortKey(s.cells[i].textContent));
        return desc ? -order : order;
      });
      for (const r of rows) body.appendChild(r);
    });
  }
}

document.addEventListener("DOMContentLoaded", () => {
  for (const t of document.querySelectorAll("table.sortable")) makeSortable(t);
  drawPlots();
});
