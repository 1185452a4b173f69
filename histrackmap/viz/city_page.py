"""The report page's city part: a table of the run's locations and a pan / zoom city viewer.

Each location's `city_view.json` (histrackmap.city.publish: decimetre offsets from an origin) sits
in a `<script type="application/json" id="city-view-N">` block and is drawn into its own SVG when
its row is clicked. Layers: the fused map, the city GT, the scenes' paths and their names (at each
path's start, 11 px high at any zoom); "colour by times observed" recolours the fused elements from
light (seen once) to dark (seen by 4+ scenes), and the legend above the map switches with it. A
metre scale bar (a round length near 120 px) follows the zoom. The hover card names an element's
id, class, score, evidence and observing scenes, or a path's scene, fold position and frames.
"""

from __future__ import annotations

import html
import json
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
<label><input type="checkbox" id="city-show-names" checked> scene names</label>
<label><input type="checkbox" id="city-by-obs"> colour by times observed</label>
<button id="city-zoom-in" type="button">+</button><button id="city-zoom-out" type="button">&minus;</button>
<button id="city-zoom-fit" type="button">fit</button></div>
{city_legend()}
<div id="city-frame"><svg id="city-map" xmlns="http://www.w3.org/2000/svg" preserveAspectRatio="xMidYMid meet"></svg>
<div id="city-scale"><div id="city-scale-bar"></div><span id="city-scale-label"></span></div></div></section>{blocks}"""


CLASS_COLOURS = ("#1e5adc", "#dc1e1e", "#28a028")  # by class id: ped crossing, divider, boundary
CLASS_NAMES = ("ped crossing", "divider", "boundary")
OBS_COLOURS = ("#f2b8a0", "#e3704a", "#b8321a", "#6e1206")  # observed by 1, 2, 3, 4+ scenes
GT_OPACITY = 0.25
PATH_COLOUR = "#555"


def _swatch(colour: str, label: str, *, width: int = 3, opacity: float = 1.0) -> str:
    return (f'<span class="city-key"><svg width="22" height="10"><line x1="1" y1="5" x2="21" y2="5" '
            f'stroke="{colour}" stroke-opacity="{opacity}" stroke-width="{width}"/></svg>{_e(label)}</span>')


def city_legend() -> str:
    """The viewer's legend: the classes (or, colouring by times observed, the observation ramp), the
    GT band and the scene paths; which of the two colourings shows follows the checkbox."""
    classes = "".join(_swatch(c, f"{n} (fused)") for c, n in zip(CLASS_COLOURS, CLASS_NAMES))
    ramp = "".join(_swatch(c, f"observed by {k + 1}{'+' if k == 3 else ''} scene{'s' if k else ''}")
                   for k, c in enumerate(OBS_COLOURS))
    common = _swatch(CLASS_COLOURS[1], "GT (faint band, class colour)", width=8, opacity=GT_OPACITY) + \
        _swatch(PATH_COLOUR, "scene path (its name at its start)", width=1)
    return (f'<div id="city-legend"><span id="city-legend-classes">{classes}</span>'
            f'<span id="city-legend-obs" style="display:none">{ramp}</span>{common}</div>')


CITY_CSS = """#cities tbody tr{cursor:pointer}#cities tbody tr:hover{background:#eef4ff}#cities tbody tr.open{background:#dde8ff}
#city-viewer{margin-top:14px;background:#fff;border:1px solid #ccc;padding:8px;display:none}#city-viewer.on{display:block}
#city-tools label{margin-right:12px}#city-legend{margin:6px 0;font-size:13px}.city-key{margin-right:14px;white-space:nowrap}
.city-key svg{vertical-align:middle;margin-right:4px}#city-frame{position:relative}
#city-map{width:100%;height:70vh;border:1px solid #eee;cursor:grab;touch-action:none}
#city-scale{position:absolute;left:12px;bottom:12px;background:rgba(255,255,255,.85);padding:2px 6px;font-size:12px;pointer-events:none}
#city-scale-bar{height:6px;border:2px solid #222;border-top:none;display:inline-block;vertical-align:middle;margin-right:6px}
.city-name{fill:#333;paint-order:stroke;stroke:#fff;stroke-width:3px;stroke-linejoin:round;pointer-events:none}"""

CITY_JS = r"""
(function(){
"use strict";
var COLOURS=__CLASS_COLOURS__, NAMES=__CLASS_NAMES__, OBS=__OBS_COLOURS__, GT_OPACITY=__GT_OPACITY__, PATH="__PATH__";
var table=document.getElementById("cities"); if(!table)return;
var svg=document.getElementById("city-map"), viewer=document.getElementById("city-viewer"), card=document.getElementById("card");
var NS="http://www.w3.org/2000/svg", view=null, box=null, home=null, opened=null, H=0;
function el(n,a,p){var e=document.createElementNS(NS,n);for(var k in a)e.setAttribute(k,a[k]);if(p)p.appendChild(e);return e;}
function pts(p){var o=[];for(var i=0;i+1<p.length;i+=2)o.push([p[i]/10,H-p[i+1]/10]);return o;}
function d(q,close){if(!q.length)return"";var s="M"+q[0][0].toFixed(1)+" "+q[0][1].toFixed(1);
  for(var i=1;i<q.length;i++)s+="L"+q[i][0].toFixed(1)+" "+q[i][1].toFixed(1);return close?s+"Z":s;}
function perPx(){var r=svg.getBoundingClientRect();return Math.max(box[2]/Math.max(r.width,1),box[3]/Math.max(r.height,1));}
function nice(m){var p=Math.pow(10,Math.floor(Math.log10(m))),best=p;[1,2,5].forEach(function(k){if(k*p<=m)best=k*p;});return best;}
function scale(){  // a bar of a round length near 120 px, and the scene names 11 px high, at this zoom
  var s=perPx(), m=nice(120*s);document.getElementById("city-scale-bar").style.width=(m/s).toFixed(1)+"px";
  document.getElementById("city-scale-label").textContent=m>=1000?(m/1000)+" km":m+" m";
  Array.prototype.forEach.call(svg.querySelectorAll(".city-name"),function(t){t.setAttribute("font-size",(11*s).toFixed(3));
    t.setAttribute("stroke-width",(3*s).toFixed(3));});}
function setBox(b){box=b;svg.setAttribute("viewBox",b.join(" "));scale();}
function byObs(){return document.getElementById("city-by-obs").checked;}
function colour(e){return byObs()?OBS[Math.min(e.n,4)-1]:COLOURS[e.c];}
function draw(v){
  while(svg.firstChild)svg.removeChild(svg.firstChild);
  var all=[];v.elements.forEach(function(e){all=all.concat(e.p);});v.paths.forEach(function(p){all=all.concat(p.p);});
  var xs=[],ys=[];for(var i=0;i+1<all.length;i+=2){xs.push(all[i]/10);ys.push(all[i+1]/10);}
  var w=Math.max.apply(null,xs.concat([1])), h=Math.max.apply(null,ys.concat([1]));H=h;
  var g={gt:el("g",{id:"city-layer-gt"},svg),paths:el("g",{id:"city-layer-paths"},svg),map:el("g",{id:"city-layer-map"},svg),
         names:el("g",{id:"city-layer-names"},svg)};
  v.gt.forEach(function(e){el("path",{d:d(pts(e.p),e.c===0),fill:"none",stroke:COLOURS[e.c],"stroke-opacity":GT_OPACITY,
    "stroke-width":8,"vector-effect":"non-scaling-stroke"},g.gt);});
  v.paths.forEach(function(p,k){var q=pts(p.p);el("path",{d:d(q,false),fill:"none",stroke:PATH,"stroke-width":1.2,
    "vector-effect":"non-scaling-stroke","data-scene":p.scene,"data-k":k,"class":"city-path"},g.paths);
    if(q.length){var t=el("text",{x:q[0][0].toFixed(1),y:q[0][1].toFixed(1),"class":"city-name","data-k":k},g.names);
      t.textContent=p.scene;}});
  v.elements.forEach(function(e,k){el("path",{d:d(pts(e.p),e.c===0),fill:e.c===0?COLOURS[0]:"none","fill-opacity":e.c===0?0.2:0,
    stroke:colour(e),"stroke-width":2.5,"vector-effect":"non-scaling-stroke","data-k":k,"class":"city-el"},g.map);});
  var m=Math.max(w,h)*0.03+5; home=[-m,-m,w+2*m,h+2*m]; setBox(home.slice());
  ["map","gt","paths","names"].forEach(function(n){g[n].style.display=document.getElementById("city-show-"+n).checked?"":"none";});
}
function openCity(row){
  if(opened)opened.classList.remove("open");opened=row;row.classList.add("open");
  var node=document.getElementById("city-view-"+row.getAttribute("data-city"));view=node?JSON.parse(node.textContent):null;
  document.getElementById("city-title").textContent=row.cells[0].textContent+" "+row.cells[1].textContent;
  viewer.classList.add("on");if(view)draw(view);else while(svg.firstChild)svg.removeChild(svg.firstChild);
}
table.tBodies[0].addEventListener("click",function(ev){var r=ev.target.closest("tr");if(r)openCity(r);});
["map","gt","paths","names"].forEach(function(n){document.getElementById("city-show-"+n).addEventListener("change",function(ev){
  var l=document.getElementById("city-layer-"+n);if(l)l.style.display=ev.target.checked?"":"none";});});
document.getElementById("city-by-obs").addEventListener("change",function(){
  document.getElementById("city-legend-classes").style.display=byObs()?"none":"";
  document.getElementById("city-legend-obs").style.display=byObs()?"":"none";if(!view)return;
  Array.prototype.forEach.call(svg.querySelectorAll(".city-el"),function(p){p.setAttribute("stroke",colour(view.elements[+p.getAttribute("data-k")]));});});
function toSvg(ev){var r=svg.getBoundingClientRect(), s=Math.max(box[2]/r.width,box[3]/r.height);
  return [box[0]+(box[2]-r.width*s)/2+(ev.clientX-r.left)*s, box[1]+(box[3]-r.height*s)/2+(ev.clientY-r.top)*s];}
function zoom(f,at){var c=at||[box[0]+box[2]/2,box[1]+box[3]/2];setBox([c[0]-(c[0]-box[0])*f,c[1]-(c[1]-box[1])*f,box[2]*f,box[3]*f]);}
function esc(t){return String(t).replace(/[&<>"]/g,function(c){return{"&":"&amp;","<":"&lt;",">":"&gt;",'"':"&quot;"}[c];});}
function scenes(e){var names=(e.sc||[]).map(function(k){return view.paths[k]?view.paths[k].scene:"?";});
  return names.length<=6?names.join(", "):names.slice(0,6).join(", ")+" and "+(names.length-6)+" more";}
function describe(t){  // the hover card's text for an element or a scene path
  if(t.classList.contains("city-el")){var e=view.elements[+t.getAttribute("data-k")];
    return "<b>element "+e.id+"</b> &middot; "+NAMES[e.c]+"<br>score "+e.s.toFixed(3)+"<br>observed by "+e.n+
      " scene(s), driven past unseen "+e.u+" time(s)<br>scenes: "+esc(scenes(e));}
  var k=+t.getAttribute("data-k"), p=view.paths[k];
  return "<b>scene "+esc(p.scene)+"</b><br>folded "+(k+1)+" of "+view.paths.length+(p.f?", "+p.f+" frames":"");}
svg.addEventListener("wheel",function(ev){if(!box)return;ev.preventDefault();zoom(ev.deltaY>0?1.2:1/1.2,toSvg(ev));},{passive:false});
var drag=null;
svg.addEventListener("pointerdown",function(ev){if(!box)return;drag=toSvg(ev);svg.setPointerCapture(ev.pointerId);});
svg.addEventListener("pointermove",function(ev){if(drag){var p=toSvg(ev);setBox([box[0]-(p[0]-drag[0]),box[1]-(p[1]-drag[1]),box[2],box[3]]);return;}
  var t=ev.target.closest(".city-el,.city-path");if(!t||!view){card.style.display="none";return;}
  card.innerHTML=describe(t);card.style.display="block";
  card.style.left=(ev.clientX+14)+"px";card.style.top=(ev.clientY+14)+"px";});
svg.addEventListener("pointerup",function(){drag=null;});
svg.addEventListener("pointerleave",function(){card.style.display="none";});
window.addEventListener("resize",function(){if(box)scale();});
document.getElementById("city-zoom-in").addEventListener("click",function(){zoom(1/1.5);});
document.getElementById("city-zoom-out").addEventListener("click",function(){zoom(1.5);});
document.getElementById("city-zoom-fit").addEventListener("click",function(){if(home)setBox(home.slice());});
window.histrackmapCities={openCity:openCity,zoom:function(f){zoom(f);},box:function(){return box.slice();},
  describe:function(t){return describe(t);}};
})();
"""


def _city_js() -> str:
    return (CITY_JS.replace("__CLASS_COLOURS__", json.dumps(CLASS_COLOURS)).replace("__CLASS_NAMES__", json.dumps(CLASS_NAMES))
            .replace("__OBS_COLOURS__", json.dumps(OBS_COLOURS)).replace("__GT_OPACITY__", str(GT_OPACITY))
            .replace("__PATH__", PATH_COLOUR))


def city_script(rows: Sequence[Mapping[str, Any]]) -> str:
    if not rows:
        return ""
    return f"<style>{CITY_CSS}</style><script>{_city_js()}</script>"
