"""The report page's city part: a table of the run's locations and a pan / zoom city viewer.

Each location's `city_view.json` (histrackmap.city.publish: decimetre offsets from an origin) sits
in a `<script type="application/json" id="city-view-N">` block and is drawn into its own SVG when
its row is clicked. Layers: the fused map, the city GT, the scenes' paths; "colour by times
observed" recolours the fused elements from light (seen once) to dark (seen by 4+ scenes). The
hover card names an element's id, class, score and evidence.
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from typing import Any

CITY_COLUMNS = (("dataset", "dataset"), ("location", "location"), ("n_scenes", "scenes"), ("GmAP", "G-mAP"),
                ("GMN_mGAP", "GlobalMapNet GAP"), ("GmAP_drives_1", "G-mAP 1 drive"), ("GmAP_drives_2_3", "G-mAP 2-3"),
                ("GmAP_drives_4plus", "G-mAP 4+"),
                ("n_pred_div", "dividers"), ("n_pred_bou", "boundaries"), ("n_pred_ped", "crossings"),
                ("area_driven_km2", "km\u00b2 driven"), ("error", "error"))
_TEXT = frozenset({"dataset", "location", "error"})


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _cell(column: str, value: Any) -> str:
    if column in _TEXT:
        return f'<td class="{"err" if column == "error" else "t"}">{_e("" if value is None else value)}</td>'
    if value is None:
        return "<td>&ndash;</td>"
    if column == "area_driven_km2":
        return f"<td>{value:.3f}</td>"
    if isinstance(value, float):
        return f"<td>{100.0 * value:.1f}</td>"
    return f"<td>{int(value)}</td>"


def _safe(text: str) -> str:
    return text.replace("</", "<\\/")  # a "</script>" inside a string must not end the block


def city_section(rows: Sequence[Mapping[str, Any]], views: Sequence[str | None]) -> str:
    if not rows:
        return ""
    head = "".join(f'<th class="{"t" if c in _TEXT else ""}">{_e(label)}</th>' for c, label in CITY_COLUMNS)
    body = "".join(f'<tr data-city="{n}">' + "".join(_cell(c, row.get(c)) for c, _ in CITY_COLUMNS) + "</tr>"
                   for n, row in enumerate(rows))
    blocks = "".join(f'<script type="application/json" id="city-view-{n}">{_safe(text)}</script>'
                     for n, text in enumerate(views) if text is not None)
    return f"""<h2>City maps ({len(rows)} location{'s' if len(rows) != 1 else ''})</h2>
<div class="wrap"><table id="cities"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>
<section id="city-viewer"><h2 id="city-title"></h2>
<div id="city-tools"><label><input type="checkbox" id="city-show-map" checked> fused map</label>
<label><input type="checkbox" id="city-show-gt" checked> GT</label>
<label><input type="checkbox" id="city-show-paths" checked> scene paths</label>
<label><input type="checkbox" id="city-by-obs"> colour by times observed</label>
<button id="city-zoom-in" type="button">+</button><button id="city-zoom-out" type="button">&minus;</button>
<button id="city-zoom-fit" type="button">fit</button></div>
<svg id="city-map" xmlns="http://www.w3.org/2000/svg" preserveAspectRatio="xMidYMid meet"></svg></section>{blocks}"""


CITY_CSS = """#cities tbody tr{cursor:pointer}#cities tbody tr:hover{background:#eef4ff}#cities tbody tr.open{background:#dde8ff}
#city-viewer{margin-top:14px;background:#fff;border:1px solid #ccc;padding:8px;display:none}#city-viewer.on{display:block}
#city-tools label{margin-right:12px}#city-map{width:100%;height:70vh;border:1px solid #eee;cursor:grab;touch-action:none}"""

CITY_JS = r"""
(function(){
"use strict";
var COLOURS=["#1e5adc","#dc1e1e","#28a028"], NAMES=["ped crossing","divider","boundary"], OBS=["#f2b8a0","#e3704a","#b8321a","#6e1206"];
var table=document.getElementById("cities"); if(!table)return;
var svg=document.getElementById("city-map"), viewer=document.getElementById("city-viewer"), card=document.getElementById("card");
var NS="http://www.w3.org/2000/svg", view=null, box=null, home=null, opened=null, H=0;
function el(n,a,p){var e=document.createElementNS(NS,n);for(var k in a)e.setAttribute(k,a[k]);if(p)p.appendChild(e);return e;}
function pts(p){var o=[];for(var i=0;i+1<p.length;i+=2)o.push([p[i]/10,H-p[i+1]/10]);return o;}
function d(q,close){if(!q.length)return"";var s="M"+q[0][0].toFixed(1)+" "+q[0][1].toFixed(1);
  for(var i=1;i<q.length;i++)s+="L"+q[i][0].toFixed(1)+" "+q[i][1].toFixed(1);return close?s+"Z":s;}
function setBox(b){box=b;svg.setAttribute("viewBox",b.join(" "));}
function colour(e){return document.getElementById("city-by-obs").checked?OBS[Math.min(e.n,4)-1]:COLOURS[e.c];}
function draw(v){
  while(svg.firstChild)svg.removeChild(svg.firstChild);
  var all=[];v.elements.forEach(function(e){all=all.concat(e.p);});v.paths.forEach(function(p){all=all.concat(p.p);});
  var xs=[],ys=[];for(var i=0;i+1<all.length;i+=2){xs.push(all[i]/10);ys.push(all[i+1]/10);}
  var w=Math.max.apply(null,xs.concat([1])), h=Math.max.apply(null,ys.concat([1]));H=h;
  var g={gt:el("g",{id:"city-layer-gt"},svg),paths:el("g",{id:"city-layer-paths"},svg),map:el("g",{id:"city-layer-map"},svg)};
  v.gt.forEach(function(e){el("path",{d:d(pts(e.p),e.c===0),fill:"none",stroke:COLOURS[e.c],"stroke-opacity":0.25,
    "stroke-width":8,"vector-effect":"non-scaling-stroke"},g.gt);});
  v.paths.forEach(function(p){el("path",{d:d(pts(p.p),false),fill:"none",stroke:"#555","stroke-width":1.2,
    "vector-effect":"non-scaling-stroke","data-scene":p.scene},g.paths);});
  v.elements.forEach(function(e,k){el("path",{d:d(pts(e.p),e.c===0),fill:e.c===0?COLOURS[0]:"none","fill-opacity":e.c===0?0.2:0,
    stroke:colour(e),"stroke-width":2.5,"vector-effect":"non-scaling-stroke","data-k":k,"class":"city-el"},g.map);});
  var m=Math.max(w,h)*0.03+5; home=[-m,-m,w+2*m,h+2*m]; setBox(home.slice());
  ["map","gt","paths"].forEach(function(n){g[n].style.display=document.getElementById("city-show-"+n).checked?"":"none";});
}
function openCity(row){
  if(opened)opened.classList.remove("open");opened=row;row.classList.add("open");
  var node=document.getElementById("city-view-"+row.getAttribute("data-city"));view=node?JSON.parse(node.textContent):null;
  document.getElementById("city-title").textContent=row.cells[0].textContent+" "+row.cells[1].textContent;
  viewer.classList.add("on");if(view)draw(view);else while(svg.firstChild)svg.removeChild(svg.firstChild);
}
table.tBodies[0].addEventListener("click",function(ev){var r=ev.target.closest("tr");if(r)openCity(r);});
["map","gt","paths"].forEach(function(n){document.getElementById("city-show-"+n).addEventListener("change",function(ev){
  var l=document.getElementById("city-layer-"+n);if(l)l.style.display=ev.target.checked?"":"none";});});
document.getElementById("city-by-obs").addEventListener("change",function(){if(!view)return;
  Array.prototype.forEach.call(svg.querySelectorAll(".city-el"),function(p){p.setAttribute("stroke",colour(view.elements[+p.getAttribute("data-k")]));});});
function toSvg(ev){var r=svg.getBoundingClientRect(), s=Math.max(box[2]/r.width,box[3]/r.height);
  return [box[0]+(box[2]-r.width*s)/2+(ev.clientX-r.left)*s, box[1]+(box[3]-r.height*s)/2+(ev.clientY-r.top)*s];}
function zoom(f,at){var c=at||[box[0]+box[2]/2,box[1]+box[3]/2];setBox([c[0]-(c[0]-box[0])*f,c[1]-(c[1]-box[1])*f,box[2]*f,box[3]*f]);}
svg.addEventListener("wheel",function(ev){if(!box)return;ev.preventDefault();zoom(ev.deltaY>0?1.2:1/1.2,toSvg(ev));},{passive:false});
var drag=null;
svg.addEventListener("pointerdown",function(ev){if(!box)return;drag=toSvg(ev);svg.setPointerCapture(ev.pointerId);});
svg.addEventListener("pointermove",function(ev){if(drag){var p=toSvg(ev);setBox([box[0]-(p[0]-drag[0]),box[1]-(p[1]-drag[1]),box[2],box[3]]);return;}
  var t=ev.target.closest(".city-el");if(!t||!view){card.style.display="none";return;}var e=view.elements[+t.getAttribute("data-k")];
  card.innerHTML="<b>element "+e.id+"</b> &middot; "+NAMES[e.c]+"<br>score "+e.s.toFixed(3)+"<br>observed by "+e.n+
    " scene(s), driven past unseen "+e.u+" time(s)";card.style.display="block";
  card.style.left=(ev.clientX+14)+"px";card.style.top=(ev.clientY+14)+"px";});
svg.addEventListener("pointerup",function(){drag=null;});
svg.addEventListener("pointerleave",function(){card.style.display="none";});
document.getElementById("city-zoom-in").addEventListener("click",function(){zoom(1/1.5);});
document.getElementById("city-zoom-out").addEventListener("click",function(){zoom(1.5);});
document.getElementById("city-zoom-fit").addEventListener("click",function(){if(home)setBox(home.slice());});
window.histrackmapCities={openCity:openCity,zoom:function(f){zoom(f);},box:function(){return box.slice();}};
})();
"""


def city_script(rows: Sequence[Mapping[str, Any]]) -> str:
    if not rows:
        return ""
    return f"<style>{CITY_CSS}</style><script>{CITY_JS}</script>"
