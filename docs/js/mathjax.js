// The equations (written $...$ and $$...$$; pymdownx.arithmatex, generic mode, hands them on as \( \) and \[ \]) are typeset by MathJax 3,
// loaded by the reader's browser only on a page that has one: the build and every other page fetch nothing.
window.MathJax = {
  tex: { inlineMath: [["\\(", "\\)"]], displayMath: [["\\[", "\\]"]], processEscapes: true, processEnvironments: true },
  options: { ignoreHtmlClass: ".*|", processHtmlClass: "arithmatex" }
};
const MATHJAX_URL = "https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js";
document$.subscribe(() => {  // Material's page-load observable (also after instant navigation)
  if (!document.querySelector(".arithmatex")) return;
  if (window.MathJax.typesetPromise) { window.MathJax.typesetPromise(); return; }
  if (document.getElementById("mathjax-script")) return;
  const s = document.createElement("script");
  s.id = "mathjax-script"; s.async = true; s.src = MATHJAX_URL;
  document.head.appendChild(s);
});
