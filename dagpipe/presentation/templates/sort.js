document.querySelectorAll('table.sortable').forEach(function(table){
  var heads=table.tHead.rows[0].cells;
  Array.prototype.forEach.call(heads,function(th,column){
    th.addEventListener('click',function(){
      var ascending=th.getAttribute('aria-sort')!=='ascending';
      Array.prototype.forEach.call(heads,function(other){other.removeAttribute('aria-sort');});
      th.setAttribute('aria-sort',ascending?'ascending':'descending');
      var body=table.tBodies[0],rows=Array.prototype.slice.call(body.rows);
      function key(row){var cell=row.cells[column];var v=cell.getAttribute('data-value');
        if(v!==null)return parseFloat(v);var t=cell.textContent.trim();return t==='-'?null:t;}
      rows.sort(function(a,b){var x=key(a),y=key(b);
        if(x===null||y===null)return (x===null)-(y===null);
        if(typeof x!==typeof y)return typeof x==='number'?-1:1;
        return (x<y?-1:x>y?1:0)*(ascending?1:-1);});
      rows.forEach(function(row){body.appendChild(row);});
    });
  });
});
