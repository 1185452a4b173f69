"""The report page's stylesheet and script (histrackmap.viz.report_page), kept as Python strings so
that they are part of the report stage's code digest. No library, no network: plain DOM and SVG.

The script: sorts the scene table by a clicked header (numbers numerically, empty last), filters
it by dataset, and opens a scene's map when its row is clicked: the scene's JSON (a
`<script type="application/json" id="view-N">` block, histrackmap.viz.scene_view) is parsed and
drawn only then, into an SVG with pan (drag), zoom (wheel, buttons), layer toggles and a hover card.
"""

CSS = """
body{font:14px/1.4 system-ui,-apple-system,"Segoe UI",sans-serif;margin:0;color:#1d1d1d;background:#fafafa}
header,main{padding:12px 20px}header{background:#fff;border-bottom:1px solid #ddd}
h1{font-size:20px;margin:0 0 4px}h2{font-size:16px;margin:18px 0 6px}.note{color:#555}
table{border-collapse:collapse;background:#fff}th,td{border:1px solid #ddd;padding:3px 7px;text-align:right;white-space:nowrap}
th{background:#f0f0f0;position:sticky;top:0}td.t,th.t{text-align:left}
#scenes th{cursor:pointer;user-select:none}#scenes th[data-dir=asc]::after{content:" \\25b2"}
#scenes th[data-dir=desc]::after{content:" \\25bc"}#scenes tbody tr{cursor:pointer}
#scenes tbody tr:hover{background:#eef4ff}#scenes tbody tr.open{background:#dde8ff}
td.err{color:#b00020;text-align:left;max-width:420px;overflow:hidden;text-overflow:ellipsis}
.wrap{max-height:60vh;overflow:auto;border:1px solid #ddd;display:inline-block;max-width:100%}
#viewer{margin-top:14px;background:#fff;border:1px solid #ccc;padding:8px;display:none}
#viewer.on{display:block}#tools label{margin-right:12px}#tools button{margin-right:4px}
#map{width:100%;height:70vh;background:#fff;border:1px solid #eee;cursor:grab;touch-action:none}
#card{position:fixed;pointer-events:none;background:#fff;border:1px solid #888;padding:5px 8px;font-size:12px;
display:none;box-shadow:0 2px 6px rgba(0,0,0,.2);max-width:320px;z-index:5}
.legend span{margin-right:14px}.sw{display:inline-block;width:18px;height:4px;vertical-align:middle;margin-right:4px}
.pooled td.m{font-weight:600}.at{color:#666;font-size:12px;margin-right:10px}.at b{color:#1d1d1d;font-weight:500}
"""

JS = r"""
(function(){
"use strict";
var COLOURS=["#1e5adc","#dc1e1e","#28a028"], NAMES=["ped crossing","divider","boundary"];
var STATUS={m:"matched (TP)",f:"false positive",d:"not counted: its GT was covered first",
  u:"not counted: no GT within the threshold + tau_valid","":"-"};
var table=document.getElementById("scenes"), body=table.tBodies[0];
function cellValue(row,k){var c=row.cells[k];var v=c.getAttribute("data-v");
  if(v===null)return c.textContent;if(v==="")return null;return parseFloat(v);}
function sortBy(k,th){
  var dir=th.getAttribute("data-dir")==="desc"?"asc":"desc";
  if(!th.hasAttribute("data-dir")&&th.classList.contains("t"))dir="asc";
  Array.prototype.forEach.call(table.tHead.rows[0].cells,function(h){h.removeAttribute("data-dir");});
  th.setAttribute("data-dir",dir);
  var rows=Array.prototype.slice.call(body.rows), s=dir==="asc"?1:-1;
  rows.sort(function(a,b){var x=cellValue(a,k),y=cellValue(b,k);
    if(x===null&&y===null)return 0;if(x===null)return 1;if(y===null)return -1;
    if(typeof x==="number"&&typeof y==="number")return s*(x-y);return s*String(x).localeCompare(String(y));});
  var frag=document.createDocumentFragment();rows.forEach(function(r){frag.appendChild(r);});body.appendChild(frag);
}
Array.prototype.forEach.call(table.tHead.rows[0].cells,function(th,k){th.addEventListener("click",function(){sortBy(k,th);});});
var filter=document.getElementById("dataset");
function applyFilter(){var want=filter.value, n=0;
  Array.prototype.forEach.call(body.rows,function(r){var show=!want||r.getAttribute("data-dataset")===want;
    r.style.display=show?"":"none";if(show)n++;});
  document.getElementById("shown").textContent=n;}
filter.addEventListener("change",applyFilter);applyFilter();

var viewer=document.getElementById("viewer"), svg=document.getElementById("map"), card=document.getElementById("card");
var NS="http://www.w3.org/2000/svg", view=null, box=null, home=null, opened=null;
function el(name,attrs,parent){var e=document.createElementNS(NS,name);for(var a in attrs)e.setAttribute(a,attrs[a]);
  if(parent)parent.appendChild(e);return e;}
function decode(p,h){var out=[],x=0,y=0;for(var i=0;i+1<p.length;i+=2){x+=p[i];y+=p[i+1];out.push([x/100,h-y/100]);}return out;}
function d(points,close){if(!points.length)return"";var s="M"+points[0][0].toFixed(2)+" "+points[0][1].toFixed(2);
  for(var i=1;i<points.length;i++)s+="L"+points[i][0].toFixed(2)+" "+points[i][1].toFixed(2);return close?s+"Z":s;}
function setBox(b){box=b;svg.setAttribute("viewBox",b.join(" "));}
function cross(g,x,y,r,cls){el("path",{d:"M"+(x-r)+" "+(y-r)+"L"+(x+r)+" "+(y+r)+"M"+(x-r)+" "+(y+r)+"L"+(x+r)+" "+(y-r),
  "class":cls,stroke:"#111","stroke-width":2,"vector-effect":"non-scaling-stroke",fill:"none"},g);}
function draw(v){
  while(svg.firstChild)svg.removeChild(svg.firstChild);
  var w=v.size[0]/100, h=v.size[1]/100, m=Math.max(w,h)*0.04+5;
  var layers={};["gt","pred","ego","marks"].forEach(function(n){layers[n]=el("g",{id:"layer-"+n},svg);});
  v.gt.forEach(function(g,k){var grp=el("g",{"data-kind":"gt","data-k":k},layers.gt);
    g.p.forEach(function(p){var pts=decode(p,h);
      if(g.c===0)el("path",{d:d(pts,true),fill:COLOURS[0],"fill-opacity":0.18,stroke:COLOURS[0],"stroke-opacity":0.3,
        "stroke-width":6,"vector-effect":"non-scaling-stroke"},grp);
      else el("path",{d:d(pts,false),fill:"none",stroke:COLOURS[g.c],"stroke-opacity":0.25,"stroke-width":9,
        "stroke-linejoin":"round","vector-effect":"non-scaling-stroke"},grp);});
    if(g.m===null&&g.mk){var c=decode(g.mk,h)[0];el("circle",{cx:c[0],cy:c[1],r:Math.max(w,h)/150+0.8,fill:"none",
      stroke:COLOURS[g.c],"stroke-width":2.5,"vector-effect":"non-scaling-stroke","class":"missed"},layers.marks);}});
  v.pred.forEach(function(p,k){var pts=decode(p.p,h), counted=(p.st==="m"||p.st==="f"||p.st==="");
    var attrs={d:d(pts,p.c===0),"data-kind":"pred","data-k":k,"vector-effect":"non-scaling-stroke",
      stroke:counted?COLOURS[p.c]:"#999","stroke-width":counted?2.5:1.5,fill:p.c===0?COLOURS[0]:"none",
      "fill-opacity":p.c===0?0.25:0};
    if(p.st==="f")attrs["stroke-dasharray"]="6 5";
    el("path",attrs,layers.pred);
    if(p.c!==0)el("path",{d:attrs.d,"class":"hit","data-kind":"pred","data-k":k,stroke:"#000","stroke-opacity":0,
      "stroke-width":10,fill:"none","vector-effect":"non-scaling-stroke","pointer-events":"stroke"},layers.pred);
    if(p.st==="f"&&p.mk){var c=decode(p.mk,h)[0];cross(layers.marks,c[0],c[1],Math.max(w,h)/250+0.5,"fp");}});
  if(v.ego.length){var e=decode(v.ego,h);el("path",{d:d(e,false),fill:"none",stroke:"#555","stroke-width":2,
    "vector-effect":"non-scaling-stroke","data-kind":"ego"},layers.ego);
    el("circle",{cx:e[0][0],cy:e[0][1],r:Math.max(w,h)/200+0.5,fill:"#555"},layers.ego);}
  home=[-m,-m,w+2*m,h+2*m];setBox(home.slice());
  ["gt","pred","ego","marks"].forEach(function(n){layers[n].style.display=document.getElementById("show-"+n).checked?"":"none";});
}
function openScene(row){
  var n=row.getAttribute("data-view");if(opened)opened.classList.remove("open");opened=row;row.classList.add("open");
  var node=document.getElementById("view-"+n);view=node?JSON.parse(node.textContent):null;
  document.getElementById("scene-title").textContent=row.getAttribute("data-dataset")+" "+row.cells[1].textContent;
  var t=view?view.thr:null;
  document.getElementById("thr").textContent=t&&(t.line!==null||t.ped!==null)?
    "G-mAP verdicts at "+[t.line!==null?t.line+" m":null,t.ped!==null?"IoU "+t.ped:null].filter(Boolean).join(" / "):"no G-mAP matching";
  viewer.classList.add("on");if(view)draw(view);else while(svg.firstChild)svg.removeChild(svg.firstChild);
  viewer.scrollIntoView({block:"start"});
}
body.addEventListener("click",function(ev){var r=ev.target.closest("tr");if(r&&r.hasAttribute("data-view"))openScene(r);});
["gt","pred","ego","marks"].forEach(function(n){document.getElementById("show-"+n).addEventListener("change",function(ev){
  var g=document.getElementById("layer-"+n);if(g)g.style.display=ev.target.checked?"":"none";});});
function toSvg(ev){var r=svg.getBoundingClientRect(), s=Math.max(box[2]/r.width,box[3]/r.height);
  var ox=box[0]+(box[2]-r.width*s)/2, oy=box[1]+(box[3]-r.height*s)/2;
  return [ox+(ev.clientX-r.left)*s,oy+(ev.clientY-r.top)*s,s];}
function zoom(f,at){var c=at||[box[0]+box[2]/2,box[1]+box[3]/2];
  setBox([c[0]-(c[0]-box[0])*f,c[1]-(c[1]-box[1])*f,box[2]*f,box[3]*f]);}
svg.addEventListener("wheel",function(ev){if(!box)return;ev.preventDefault();zoom(ev.deltaY>0?1.2:1/1.2,toSvg(ev));},{passive:false});
var drag=null;
svg.addEventListener("pointerdown",function(ev){if(!box)return;drag=toSvg(ev);svg.setPointerCapture(ev.pointerId);svg.style.cursor="grabbing";});
svg.addEventListener("pointermove",function(ev){if(drag){var p=toSvg(ev);setBox([box[0]-(p[0]-drag[0]),box[1]-(p[1]-drag[1]),box[2],box[3]]);return;}
  hover(ev);});
svg.addEventListener("pointerup",function(){drag=null;svg.style.cursor="";});
svg.addEventListener("pointerleave",function(){card.style.display="none";});
document.getElementById("zoom-in").addEventListener("click",function(){zoom(1/1.5);});
document.getElementById("zoom-out").addEventListener("click",function(){zoom(1.5);});
document.getElementById("zoom-fit").addEventListener("click",function(){if(home)setBox(home.slice());});
function frames(f,n){return "frames "+f[0]+"-"+f[1]+" ("+n+")";}
function hover(ev){var t=ev.target.closest("[data-kind]");if(!t||!view||t.getAttribute("data-kind")==="ego"){
    card.style.display=t&&t.getAttribute("data-kind")==="ego"?"block":"none";
    if(t)card.innerHTML="<b>ego path</b><br>"+(view.ego.length/2)+" frames";
    if(t){card.style.left=(ev.clientX+14)+"px";card.style.top=(ev.clientY+14)+"px";}return;}
  var k=+t.getAttribute("data-k"), html;
  if(t.getAttribute("data-kind")==="pred"){var p=view.pred[k];
    html="<b>instance "+p.i+"</b> &middot; "+NAMES[p.c]+"<br>score "+p.s.toFixed(3)+" &middot; "+frames(p.f,p.n)+
      "<br>"+STATUS[p.st]+"<br>matched GT: "+(p.g.length?p.g.join(", "):"none")+
      (p.d===undefined?"":p.c===0?" &middot; best IoU "+p.d.toFixed(2):" &middot; nearest GT "+p.d.toFixed(2)+" m");}
  else{var g=view.gt[k];
    html="<b>GT track "+g.i+"</b> &middot; "+NAMES[g.c]+"<br>"+frames(g.f,g.n)+"<br>"+
      (g.m===null?"missed":"matched by instance "+g.m);}
  card.innerHTML=html;card.style.display="block";card.style.left=(ev.clientX+14)+"px";card.style.top=(ev.clientY+14)+"px";}
window.histrackmapReport={openScene:openScene,sortBy:sortBy};
})();
"""
