//! A small element tree over quick-xml that keeps each element's line and column,
//! so that every later error can point at the place in the file it came from.

use quick_xml::events::Event;
use quick_xml::Reader;
use std::path::Path;

use super::error::SceneError;

/// Deepest element nesting a scene may have. The course's files nest five deep; the
/// tree is walked and dropped recursively, so an unbounded depth (a 228 KB file of
/// 40,000 nested elements) would overflow a thread's stack instead of being refused.
pub const MAX_XML_DEPTH: usize = 64;

/// Most elements plus attributes a scene may have. The course's largest has 1,639
/// elements; each costs about 150 bytes in the tree, so this caps a tree at about
/// 150 MB whatever the file (60 MiB of `<a/>` would otherwise be 2.2 GB).
pub const MAX_XML_NODES: usize = 1_000_000;

/// Most attributes one element may have (the course's elements have at most four).
pub const MAX_XML_ATTRIBUTES: usize = 64;

/// Longest element or attribute name: names are quoted in warnings the farm keeps.
pub const MAX_XML_NAME: usize = 256;

/// One XML element: its name, attributes, concatenated text and children.
#[derive(Debug, Clone)]
pub struct Element {
    pub name: String,
    pub attrs: Vec<(String, String)>,
    pub text: String,
    pub children: Vec<Element>,
    pub line: usize,
    pub column: usize,
}

impl Element {
    pub fn attr(&self, name: &str) -> Option<&str> {
        self.attrs.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }

    pub fn child(&self, name: &str) -> Option<&Element> {
        self.children.iter().find(|c| c.name == name)
    }

    pub fn children_named<'a>(&'a self, name: &'a str) -> impl Iterator<Item = &'a Element> + 'a {
        self.children.iter().filter(move |c| c.name == name)
    }
}

/// Line and column of byte offsets that only grow: each call scans just the bytes since
/// the last (a scan from the start per element made large files quadratic).
struct LineTracker<'a> {
    text: &'a [u8],
    offset: usize,
    line: usize,
    line_start: usize,
}

impl<'a> LineTracker<'a> {
    fn new(text: &'a str) -> Self {
        LineTracker { text: text.as_bytes(), offset: 0, line: 1, line_start: 0 }
    }
    fn at(&mut self, offset: usize) -> (usize, usize) {
        let offset = offset.min(self.text.len());
        if offset < self.offset {
            return line_col_bytes(self.text, offset);
        }
        for (i, &b) in self.text[self.offset..offset].iter().enumerate() {
            if b == b'\n' {
                self.line += 1;
                self.line_start = self.offset + i + 1;
            }
        }
        self.offset = offset;
        (self.line, offset - self.line_start + 1)
    }
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    line_col_bytes(text.as_bytes(), offset)
}

fn line_col_bytes(text: &[u8], offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.iter().filter(|&&b| b == b'\n').count() + 1;
    let column = offset - before.iter().rposition(|&b| b == b'\n').map_or(0, |p| p + 1) + 1;
    (line, column)
}

/// Parses a whole document into its root element.
pub fn parse_document(file: &Path, text: &str) -> Result<Element, SceneError> {
    let mut reader = Reader::from_str(text);
    let mut stack: Vec<Element> = Vec::new();
    let mut root: Option<Element> = None;
    let mut lines = LineTracker::new(text);
    let mut nodes = 0usize;
    let xml_err = |pos: usize, msg: String| {
        let (line, column) = line_col(text, pos);
        SceneError::Xml { file: file.to_path_buf(), line, column, message: msg }
    };
    loop {
        let pos = reader.buffer_position() as usize;
        let event = reader.read_event().map_err(|e| xml_err(reader.error_position() as usize, e.to_string()))?;
        match event {
            Event::Start(ref start) | Event::Empty(ref start) => {
                let is_empty = matches!(event, Event::Empty(_));
                let (line, column) = lines.at(pos);
                if !is_empty && stack.len() >= MAX_XML_DEPTH {
                    return Err(SceneError::Xml {
                        file: file.to_path_buf(),
                        line,
                        column,
                        message: format!("elements nested more than {MAX_XML_DEPTH} deep (the limit)"),
                    });
                }
                nodes += 1;
                if start.name().as_ref().len() > MAX_XML_NAME {
                    let message = format!(
                        "an element name of {} bytes (the limit is {MAX_XML_NAME})",
                        start.name().as_ref().len()
                    );
                    return Err(SceneError::Xml { file: file.to_path_buf(), line, column, message });
                }
                let name = String::from_utf8_lossy(start.name().as_ref()).into_owned();
                let mut attrs = Vec::new();
                for (i, attr) in start.attributes().enumerate() {
                    // quick-xml checks each attribute against the ones before it for a
                    // duplicate: quadratic in an element's attributes, so they are few.
                    if i == MAX_XML_ATTRIBUTES {
                        let message = format!("an element with more than {MAX_XML_ATTRIBUTES} attributes (the limit)");
                        return Err(SceneError::Xml { file: file.to_path_buf(), line, column, message });
                    }
                    nodes += 1;
                    let attr = attr.map_err(|e| xml_err(pos, format!("bad attribute: {e}")))?;
                    if attr.key.as_ref().len() > MAX_XML_NAME {
                        let message = format!(
                            "an attribute name of {} bytes (the limit is {MAX_XML_NAME})",
                            attr.key.as_ref().len()
                        );
                        return Err(SceneError::Xml { file: file.to_path_buf(), line, column, message });
                    }
                    let key = String::from_utf8_lossy(attr.key.as_ref()).into_owned();
                    let value = attr
                        .unescape_value()
                        .map_err(|e| xml_err(pos, format!("bad attribute value: {e}")))?
                        .into_owned();
                    attrs.push((key, value));
                }
                if nodes > MAX_XML_NODES {
                    return Err(SceneError::Xml {
                        file: file.to_path_buf(),
                        line,
                        column,
                        message: format!("more than {MAX_XML_NODES} elements and attributes (the limit)"),
                    });
                }
                let element = Element { name, attrs, text: String::new(), children: Vec::new(), line, column };
                if is_empty {
                    attach(&mut stack, &mut root, element, || xml_err(pos, "more than one root element".into()))?;
                } else {
                    stack.push(element);
                }
            }
            Event::End(_) => {
                let element = stack.pop().ok_or_else(|| xml_err(pos, "closing tag without an opening tag".into()))?;
                attach(&mut stack, &mut root, element, || xml_err(pos, "more than one root element".into()))?;
            }
            Event::Text(t) => {
                if let Some(top) = stack.last_mut() {
                    let s = t.decode().map_err(|e| xml_err(pos, format!("bad text: {e}")))?;
                    top.text.push_str(&s);
                }
            }
            Event::CData(t) => {
                if let Some(top) = stack.last_mut() {
                    top.text.push_str(&String::from_utf8_lossy(&t));
                }
            }
            Event::GeneralRef(r) => {
                if let Some(top) = stack.last_mut() {
                    let name = String::from_utf8_lossy(&r).into_owned();
                    let resolved = match name.as_str() {
                        "lt" => "<",
                        "gt" => ">",
                        "amp" => "&",
                        "apos" => "'",
                        "quot" => "\"",
                        _ => return Err(xml_err(pos, format!("unknown entity &{name};"))),
                    };
                    top.text.push_str(resolved);
                }
            }
            Event::Eof => break,
            _ => {}
        }
    }
    if let Some(open) = stack.last() {
        return Err(SceneError::Xml {
            file: file.to_path_buf(),
            line: open.line,
            column: open.column,
            message: format!("element <{}> is never closed", open.name),
        });
    }
    root.ok_or_else(|| xml_err(0, "the document has no root element".into()))
}

fn attach(
    stack: &mut [Element],
    root: &mut Option<Element>,
    element: Element,
    duplicate_root: impl FnOnce() -> SceneError,
) -> Result<(), SceneError> {
    match stack.last_mut() {
        Some(parent) => parent.children.push(element),
        None if root.is_none() => *root = Some(element),
        None => return Err(duplicate_root()),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_lines_and_text() {
        let doc = "<Scene>\n  <A x=\"1\">1 2 <!-- c --> 3</A>\n  <B/>\n</Scene>";
        let root = parse_document(Path::new("t.xml"), doc).unwrap();
        assert_eq!(root.name, "Scene");
        let a = root.child("A").unwrap();
        assert_eq!(a.line, 2);
        assert_eq!(a.attr("x"), Some("1"));
        assert_eq!(a.text.split_whitespace().collect::<Vec<_>>(), ["1", "2", "3"]);
        assert_eq!(root.child("B").unwrap().line, 3);
    }

    #[test]
    fn malformed_xml_names_the_line() {
        let doc = "<Scene>\n<A>1</B>\n</Scene>";
        let err = parse_document(Path::new("bad.xml"), doc).unwrap_err().to_string();
        assert!(err.contains("bad.xml:2"), "{err}");
    }

    #[test]
    fn nesting_past_the_limit_is_refused_at_its_line() {
        let deep = |d: usize| format!("<Scene>\n{}{}</Scene>", "<a>".repeat(d), "</a>".repeat(d));
        // The root and MAX_XML_DEPTH - 1 below it parse; one more does not.
        assert!(parse_document(Path::new("n.xml"), &deep(MAX_XML_DEPTH - 1)).is_ok());
        let err = parse_document(Path::new("n.xml"), &deep(MAX_XML_DEPTH)).unwrap_err().to_string();
        assert!(err.contains("n.xml:2:") && err.contains("nested more than 64 deep"), "{err}");
        // 40,000 deep (the file that overflowed a server's stack) is refused the same way,
        // on a thread with a small stack.
        let text = deep(40_000);
        let err = std::thread::Builder::new()
            .stack_size(256 << 10)
            .spawn(move || parse_document(Path::new("n.xml"), &text).unwrap_err().to_string())
            .unwrap()
            .join()
            .unwrap();
        assert!(err.contains("nested more than"), "{err}");
        // Empty elements do not nest.
        assert!(parse_document(Path::new("n.xml"), &format!("{}<b/>{}", "<a>".repeat(63), "</a>".repeat(63))).is_ok());
    }

    #[test]
    fn elements_and_attributes_past_the_limit_are_refused() {
        let many = |n: usize| format!("<Scene>{}</Scene>", "<a/>".repeat(n));
        assert!(parse_document(Path::new("m.xml"), &many(MAX_XML_NODES - 1)).is_ok());
        let err = parse_document(Path::new("m.xml"), &many(MAX_XML_NODES)).unwrap_err().to_string();
        assert!(err.contains("more than 1000000 elements and attributes"), "{err}");
        // Attributes count as nodes, and an element has few of them.
        let attrs = |n: usize| (0..n).map(|i| format!("x{i}=\"\" ")).collect::<String>();
        let err = parse_document(Path::new("m.xml"), &format!("<Scene><a {}/></Scene>", attrs(65))).unwrap_err();
        assert!(err.to_string().contains("more than 64 attributes"), "{err}");
        let elements = format!("<Scene>{}</Scene>", format!("<a {}/>", attrs(9)).repeat(MAX_XML_NODES / 10));
        assert!(
            parse_document(Path::new("m.xml"), &elements).is_err(),
            "nine attributes and an element, 100,000 times"
        );
        let long = format!("<Scene><{0}/></Scene>", "a".repeat(MAX_XML_NAME + 1));
        let err = parse_document(Path::new("m.xml"), &long).unwrap_err().to_string();
        assert!(err.contains("an element name of 257 bytes") && err.len() < 200, "{err}");
    }

    #[test]
    fn unclosed_element_is_an_error() {
        let err = parse_document(Path::new("u.xml"), "<Scene>\n<A>").unwrap_err().to_string();
        assert!(err.contains("u.xml"), "{err}");
    }
}
