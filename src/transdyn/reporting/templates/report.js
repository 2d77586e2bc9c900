(function () {
  function key(cell) {
    var raw = cell.getAttribute('data-sort');
    return raw === null ? cell.textContent.trim() : Number(raw);
  }
  function compare(a, b) {
    if (typeof a === 'number' && typeof b === 'number') {
      if (isNaN(a) || isNaN(b)) { return isNaN(a) - isNaN(b); }  // NaN last
      return a - b;
    }
    return String(a).localeCompare(String(b), undefined, {numeric: true});
  }
  function sortBy(table, column, header) {
    var ascending = header.getAttribute('aria-sort') !== 'ascending';
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (r, s) {
      var order = compare(key(r.cells[column]), key(s.cells[column]));
      return ascending ? order : -order;
    });
    rows.forEach(function (row) { body.appendChild(row); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th) { th.removeAttribute('aria-sort'); });
    header.setAttribute('aria-sort', ascending ? 'ascending' : 'descending');
  }
  function filter(table, text, count) {
    var words = text.toLowerCase().split(/\s+/).filter(Boolean);
    var shown = 0;
    Array.prototype.forEach.call(table.tBodies[0].rows, function (row) {
      var content = row.textContent.toLowerCase();
      var keep = words.every(function (w) { return content.indexOf(w) >= 0; });
      row.style.display = keep ? '' : 'none';
      shown += keep ? 1 : 0;
    });
    count.textContent = words.length ? shown + ' of ' + table.tBodies[0].rows.length + ' rows' : '';
  }
  function makeInteractive(table) {
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, column) {
      th.title = 'click to sort';
      th.addEventListener('click', function () { sortBy(table, column, th); });
    });
    var box = document.createElement('input');
    box.type = 'search';
    box.className = 'filter';
    box.placeholder = 'filter rows (every word must match)';
    var count = document.createElement('span');
    count.className = 'filter-count';
    box.addEventListener('input', function () { filter(table, box.value, count); });
    table.parentNode.insertBefore(box, table);
    table.parentNode.insertBefore(count, table);
    table.classList.add('interactive');
  }
  document.querySelectorAll('table.data').forEach(makeInteractive);
  document.querySelectorAll('figure.zoomable').forEach(function (figure) {
    figure.addEventListener('click', function () { figure.classList.toggle('zoomed'); });
  });
  document.addEventListener('keydown', function (event) {
    if (event.key === 'Escape') {
      document.querySelectorAll('figure.zoomed').forEach(function (f) { f.classList.remove('zoomed'); });
    }
  });
  document.documentElement.setAttribute('data-report-js', 'ready');
})();
