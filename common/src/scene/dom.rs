//! A small element tree over quick-xml that keeps each element's line and column,
//! so that every later error can point at the place in the file it came from.

use quick_xml::events::Event;
use quick_xml::Reader;
use std::path::Path;

use super::error::SceneError;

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
                let name = String::from_utf8_lossy(start.name().as_ref()).into_owned();
                let mut attrs = Vec::new();
                for attr in start.attributes() {
                    let attr = attr.map_err(|e| xml_err(pos, format!("bad attribute: {e}")))?;
                    let key = String::from_utf8_lossy(attr.key.as_ref()).into_owned();
                    let value = attr
                        .unescape_value()
                        .map_err(|e| xml_err(pos, format!("bad attribute value: {e}")))?
                        .into_owned();
                    attrs.push((key, value));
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
    fn unclosed_element_is_an_error() {
        let err = parse_document(Path::new("u.xml"), "<Scene>\n<A>").unwrap_err().to_string();
        assert!(err.contains("u.xml"), "{err}");
    }
}
