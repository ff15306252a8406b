// Labelling instructions as safe HTML (issue 40). The service refuses raw HTML in them, but the
// page does not rely on it: everything is escaped first, then a small subset of Markdown is
// formed from the escaped text: paragraphs, lists (- * + or 1.), **bold**, *italic*, `code`,
// and [links](https://...) to http and https URLs only (anything else stays text).

const ESCAPES = { "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" };

export function escapeHtml(text) {
  return String(text).replace(/[&<>"']/g, (c) => ESCAPES[c]);
}

// one line of escaped text: code spans and links are set aside first, so that nothing inside
// them (a URL's * or _) is formatted, then put back
function inline(escaped) {
  const kept = [];
  const keep = (html) => `\u0000${kept.push(html) - 1}\u0000`;
  let s = escaped.replace(/`([^`]+)`/g, (_, code) => keep(`<code>${code}</code>`));
  s = s.replace(/\[([^\]]+)\]\((https?:\/\/[^\s()]+)\)/g,
    (_, label, url) => keep(`<a href="${url}" target="_blank" rel="noopener noreferrer">${emphasis(label)}</a>`));
  s = emphasis(s);
  return s.replace(/\u0000(\d+)\u0000/g, (_, i) => kept[Number(i)]);
}

function emphasis(s) {
  return s.replace(/\*\*(\S(?:[^*]*\S)?)\*\*/g, "<strong>$1</strong>")
    .replace(/(^|[^*\w])\*(\S(?:[^*]*\S)?)\*(?![*\w])/g, "$1<em>$2</em>");
}

const BULLET = /^\s*[-*+]\s+(.*)$/;
const NUMBERED = /^\s*\d{1,9}[.)]\s+(.*)$/;

// the Markdown text as an HTML string that holds only p, ul, ol, li, strong, em, code and a
export function renderMarkdown(text) {
  const out = [];
  let paragraph = [];
  let list = null;  // {tag, items}
  const endParagraph = () => {
    if (paragraph.length) out.push(`<p>${paragraph.map(inline).join("<br>")}</p>`);
    paragraph = [];
  };
  const endList = () => {
    if (list) out.push(`<${list.tag}>${list.items.map((i) => `<li>${inline(i)}</li>`).join("")}</${list.tag}>`);
    list = null;
  };
  for (const raw of escapeHtml(text ?? "").split(/\r?\n/)) {
    const bullet = raw.match(BULLET), numbered = bullet ? null : raw.match(NUMBERED);
    if (bullet || numbered) {
      const tag = bullet ? "ul" : "ol";
      endParagraph();
      if (list && list.tag !== tag) endList();
      list ??= { tag, items: [] };
      list.items.push((bullet ?? numbered)[1]);
    } else if (!raw.trim()) {
      endParagraph();
      endList();
    } else if (list && /^\s+\S/.test(raw)) {
      list.items[list.items.length - 1] += " " + raw.trim();  // an item's continued line
    } else {
      endList();
      paragraph.push(raw.trim().replace(/^#{1,6}\s+/, ""));  // a heading reads as its text
    }
  }
  endParagraph();
  endList();
  return out.join("");
}
